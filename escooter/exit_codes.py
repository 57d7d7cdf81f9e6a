"""Exit statuses of every `escooter` subcommand, one home for all of them."""

EXIT_OK = 0
EXIT_FAILURE = 1  # the tool could not do its job (a bus failed, a node crashed, ...)
EXIT_USAGE = 2  # the input was wrong: the same status as argparse's own usage errors
EXIT_INTERRUPTED = 130  # SIGINT, as a shell reports it
