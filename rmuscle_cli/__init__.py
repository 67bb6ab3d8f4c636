"""The `rmuscle` command line: thin modules that parse, call library code, print."""
