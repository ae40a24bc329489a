"""The `modfl` command's first lines: a Ctrl-C while the command is still importing (torch, typer, rich take seconds)
ends it like one during work - one line, exit 130 - instead of a KeyboardInterrupt traceback. Nothing heavy is
imported before the handler is in place."""

import sys


def main() -> None:
    try:
        from modfl.cli import main as cli_main
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        sys.exit(130)
    cli_main()
