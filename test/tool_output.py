"""A command-line tool's `main` run in the test's process with its output captured: the one way
the tests read what a tool printed (pytest's capsys where a test also reads other output)."""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable


def run_tool(main: Callable[[list[str]], int], *arguments: str) -> tuple[int, str, str]:
    """main(arguments)'s exit status, stdout and stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = main(list(arguments))
    return status, out.getvalue(), err.getvalue()


def tool_stdout(main: Callable[[list[str]], int], *arguments: str) -> str:
    """main(arguments)'s stdout; fails, showing its stderr, unless it exits 0."""
    status, stdout, stderr = run_tool(main, *arguments)
    assert status == 0, f"exit status {status}:\n{stderr}"
    return stdout
