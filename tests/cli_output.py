"""Test helper: a CLI run that failed the way bundlebody promises (exit 2, one line ``error: ...``, no traceback)."""

from __future__ import annotations


def one_line_error(result, *fragments: str) -> str:
    """Assert ``result`` (a typer ``CliRunner`` result) exited 2 with exactly one output line starting
    ``error: ``, no traceback, and every ``fragment`` in it; returns that line."""
    text = result.output.strip()
    assert result.exit_code == 2, result.output
    assert len(text.splitlines()) == 1 and text.startswith("error: "), result.output
    assert "Traceback" not in result.output, result.output
    for fragment in fragments:
        assert fragment in text, (fragment, text)
    return text
