"""User-facing errors.

Every problem a user can cause (a bad file, a missing field, a wrong flag) is raised as a
:class:`PropsenseError` whose message is one line naming the file, the field and the fix.
The CLI prints that line and exits non-zero; it never shows a traceback for these.
"""

from __future__ import annotations

from pathlib import Path


class PropsenseError(Exception):
    """An error caused by the user's input, with a one-line message meant for them."""

    exit_code = 2

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        text = message if path is None else f"{path}: {message}"
        super().__init__(" ".join(text.split()))


class FormatError(PropsenseError):
    """A file is not in the format it claims to be, is truncated or is corrupt."""


class ConfigError(PropsenseError):
    """``meta.toml`` (or another configuration) has a missing or ill-typed field."""


class OutputExistsError(PropsenseError):
    """An output directory already holds results; refused unless ``--force``."""


def run_script(main, prog: str) -> None:
    """Run a script's ``main()`` and exit with its status; a :class:`PropsenseError` (a missing or
    malformed input) becomes one line ``prog: message`` on stderr and its ``exit_code``, never a
    traceback. For the scripts under ``bench/``; the CLI has its own dispatcher."""
    import sys

    try:
        status = main()
    except PropsenseError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        raise SystemExit(exc.exit_code) from None
    raise SystemExit(status)
