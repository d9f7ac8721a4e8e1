"""Attack levels: the largest certified (`bisection`), the smallest breaking (`breaking`), the
K search (`ksearch`), and the table per limit that `nncert bisect` prints (`per_limit`)."""
