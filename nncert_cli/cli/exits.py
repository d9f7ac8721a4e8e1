"""Exit codes, and the command-line names of library arguments: what the group needs to turn an
error into one line and a code, kept apart from cli/app.py so that `nncert --help` loads no more.

Exit codes: 0 certified / no limit broken, 1 not certified, inconclusive or a limit broken,
2 bad input (one `Error:` line on stderr, never a traceback), 3 an internal error (a bug),
4 a fault of the run itself (a batch worker killed): one `Error:` line; a rerun may succeed,
130 interrupted (Ctrl-C: 128 + SIGINT, as shells report it).
"""

EXIT_OK, EXIT_FAIL, EXIT_INPUT, EXIT_INTERNAL, EXIT_FAULT = 0, 1, 2, 3, 4
EXIT_INTERRUPTED = 130

# Library argument -> the command's parameter that sets it, where their names differ: the CLI
# reports an ArgumentError under the option the user typed (errors.py).
PARAMETER_OF = {"T": "horizon", "w_inf": "w", "x_lim": "xlim", "rel_tol": "tol"}
