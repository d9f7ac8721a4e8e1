# expect: the spec is empty
# A spec file with nothing but comments.
