"""Attacks on the loop: designed and optimised persistent attacks (`search`), Monte Carlo,
and both over many targets at once (`sweep`)."""
