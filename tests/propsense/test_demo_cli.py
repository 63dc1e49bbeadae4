"""`propsense demo` refuses bad settings and never overwrites a report it did not write."""

import pytest

from propsense.cli import main


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--duration", "0"], "--duration must be > 0"),
        (["--resolution", "wide"], "--resolution must look like 1280x720"),
        (["--jobs", "0"], "--jobs must be >= 1"),
        (["--scenarios", "validation,nope"], "unknown scenario 'nope'"),  # once after simulating validation
    ],
)
def test_bad_settings_are_refused(tmp_path, capsys, argv, message):
    assert main(["demo", "--out", str(tmp_path / "d"), "--quiet"] + argv) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "d").exists()  # refused before anything is written


def test_foreign_report_is_not_overwritten(tmp_path, capsys):
    (tmp_path / "report.md").write_text("my notes")
    assert main(["demo", "--out", str(tmp_path), "--duration", "1", "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err
    assert (tmp_path / "report.md").read_text() == "my notes"
