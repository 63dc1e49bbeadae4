"""`propsense eval` refuses bad inputs with one line naming the path (no traceback)."""

from propsense.cli import main


def test_eval_on_a_missing_directory_names_it(tmp_path, capsys):
    missing = tmp_path / "no_such_log"
    code = main(["eval", str(missing), "--out", str(tmp_path / "out"), "--quiet", "--no-video"])
    err = capsys.readouterr().err
    assert code != 0
    assert str(missing) in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_eval_refuses_a_log_without_ground_truth(tmp_path, capsys, fabric):
    log = fabric.write_log(tmp_path / "bare", with_truth=False)
    code = main(["eval", str(log), "--out", str(tmp_path / "out"), "--quiet", "--no-video"])
    err = capsys.readouterr().err
    assert code != 0
    assert "ground truth" in err and str(log) in err
    assert not (tmp_path / "out" / "summary.json").exists()
