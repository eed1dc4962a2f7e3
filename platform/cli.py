"""What every ``python -m platform.*`` command shares: exit codes, error lines and safe printing.

    def main(argv=None) -> int:
        console = cli.console()
        return cli.run(lambda: _main(argv, console), console)

:func:`run` is the one place a CLI maps errors to exit codes (docs/ARCHITECTURE.md, conventions): 0 success,
2 bad input (:class:`~sim.errors.BadInputError`: a spec, an argument, a damaged file), 1 a failure
while running (any other :class:`~sim.errors.RacingError`), 130 Ctrl-C. Consoles come from
:func:`console`: markup and highlighting are off, so a value that looks like rich markup (a lap id,
a path, a query result ``[/x]``) is printed as it is and never interpreted.
"""

from __future__ import annotations

from collections.abc import Callable

from rich.console import Console
from rich.text import Text

from sim.errors import BadInputError, RacingError

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130
PIPED_WIDTH = 400  # columns when not a terminal: rich tables size to their content, nothing folds


def console(*, stderr: bool = False, **options: object) -> Console:
    """A console that prints every string literally (no markup, no highlighting). When it does not
    write to a terminal, lines are never wrapped (ids and suggested commands are copy-pasted from
    logs) and tables get room for their widest row."""
    out = Console(stderr=stderr, markup=False, highlight=False, **options)
    if out.is_terminal or "width" in options:
        return out
    return Console(stderr=stderr, markup=False, highlight=False, soft_wrap=True, width=PIPED_WIDTH, **options)


def error(out: Console, message: object, *, label: str = "error") -> None:
    """``error: message`` with the label in red and the message printed literally."""
    out.print(Text.assemble((f"{label}:", "red"), " ", str(message)), soft_wrap=True)


def run(body: Callable[[], int], out: Console, *, failure_types: tuple[type[BaseException], ...] = ()) -> int:
    """Run a CLI's body; bad input -> 2, a failure while running (or ``failure_types``) -> 1, Ctrl-C -> 130."""
    try:
        return body()
    except BadInputError as exc:
        error(out, exc)
        return EXIT_BAD_INPUT
    except (RacingError, *failure_types) as exc:
        error(out, exc, label="failed")
        return EXIT_FAILED
    except KeyboardInterrupt:
        out.print("interrupted", soft_wrap=True)
        return EXIT_INTERRUPTED


def positive_int(text: str) -> int:
    """An argparse type: an integer of at least 1."""
    import argparse

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is not a positive integer")
    return value


__all__ = ["EXIT_BAD_INPUT", "EXIT_FAILED", "EXIT_INTERRUPTED", "EXIT_OK", "console", "error", "positive_int", "run"]
