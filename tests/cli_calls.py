"""Helpers for tests that call the run command in-process."""


def must_not_train(*args, **kwargs):
    """Stands in for the training loop where bad input must be refused before it."""
    raise AssertionError("bad input reached training")


def exit_code(call) -> int:
    """The command's return value, or the code argparse exits with on its own errors."""
    try:
        return call()
    except SystemExit as exit_info:
        return exit_info.code
