"""The CLI under test, shared by the test modules: invoke a command in-process, check a clean error."""

from typer.testing import CliRunner

from sosmc.cli import app

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def assert_clean_error(result, *needles):
    """Exit status 2 and exactly one line ``error: …`` containing each needle, no traceback."""
    assert result.exit_code == 2, result.output
    text = result.output
    assert "Traceback" not in text
    lines = text.rstrip("\n").split("\n")  # an empty line before or after the message counts as a line
    assert len(lines) == 1 and lines[0].startswith("error: "), repr(text)
    for n in needles:
        assert n in text, text
