"""``cellsight bench all --quick`` (issue 28 item 8): each benchmark's quick protocol through the CLI in this process,
the headline figures in one table; a failing benchmark gives a row with its exit code and a non-zero overall exit."""

from __future__ import annotations

import json

import typer

from cellsight.bench import all as bench_all
from cellsight.cli.main import main
from cellsight.core.errors import InputError


def test_quick_sim_gives_its_headline_row_and_files(tmp_path, capsys):
    out = tmp_path / "all"
    assert main(["bench", "all", "--quick", "--only", "sim", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert [r["benchmark"] for r in s["rows"]] == ["sim"] and s["exit_code"] == 0 and s["failed"] == []
    (row,) = s["rows"]
    assert row["exit_code"] == 0 and row["command"] == f"cellsight -q bench sim --quick --out {out / 'sim'}"
    assert (out / "sim" / "summary.json").is_file() and row["wall_s"] > 0 and s["total_wall_s"] >= row["wall_s"]
    fps = row["figures"][0]
    assert fps["figure"].endswith("fps") and fps["ours"] > 0 and fps["target"] == 20.0 and fps["met"] in ("met",
                                                                                                          "missed")
    assert s["machine"]["cpu"] and s["date"]
    md = (out / "headline.md").read_text()
    assert "| benchmark | command | figure | ours | target | wall s |" in md
    assert f"| sim | `{row['command']}` | {fps['figure']} |" in md
    assert "sim" in capsys.readouterr().out  # the outer command still prints after the inner `-q` runs


def _fake_extraction(n, progress=None):
    return {"rows": [], "success": 1.0, "motion_ratio_40": 0.33}


def test_a_failing_bench_gives_its_exit_code_and_the_others_still_run(tmp_path, monkeypatch, capsys):
    import cellsight.bench.calibration as calibration
    import cellsight.bench.tuberack_extraction as extraction

    def broken(*a, **k):
        raise InputError("no calibration today")

    monkeypatch.setattr(calibration, "run", broken)
    monkeypatch.setattr(extraction, "run", _fake_extraction)
    out = tmp_path / "all"
    stale = out / "calibration" / "summary.json"  # a previous run's figures must not be reported
    stale.parent.mkdir(parents=True)
    stale.write_text(json.dumps({"six_pairs_sigma1": {"kabsch": {"rot_deg_median": 0.1}}}))
    code = main(["bench", "all", "--quick", "--only", "calibration,tuberack-extraction", "--out", str(out)])
    assert code == 3
    s = json.loads((out / "summary.json").read_text())
    ext, cal = s["rows"]  # the table's order, not --only's
    assert (cal["benchmark"], cal["exit_code"], cal["figures"]) == ("calibration", 3, [])
    assert ext["exit_code"] == 0 and [f["ours"] for f in ext["figures"]] == [1.0, 0.33]
    assert [f["met"] for f in ext["figures"]] == ["met", "met"]
    assert s["exit_code"] == 3 and s["failed"] == ["calibration"]
    md = (out / "headline.md").read_text()
    assert "| calibration | `cellsight -q bench calibration --quick --out" in md and "(exit code 3)" in md
    assert "no calibration today" in capsys.readouterr().err


def _write_empty(summary, path):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("{}")


def test_an_internal_error_is_exit_1_and_missing_figures_fail_too(tmp_path, monkeypatch):
    import cellsight.bench.tuberack_extraction as extraction

    def crash(*a, **k):
        raise RuntimeError("boom")

    monkeypatch.setattr(extraction, "run", crash)
    assert main(["bench", "all", "--quick", "--only", "tuberack-extraction", "--out", str(tmp_path / "a")]) == 1
    import cellsight.cli.bench as bench_cli

    monkeypatch.setattr(extraction, "run", _fake_extraction)  # ran, but its summary.json lacks the headline figures
    monkeypatch.setattr(bench_cli, "write_json", _write_empty)
    assert main(["bench", "all", "--quick", "--only", "tuberack-extraction", "--out", str(tmp_path / "b")]) == 1
    (row,) = json.loads((tmp_path / "b" / "summary.json").read_text())["rows"]
    assert row["exit_code"] == 0 and row["figures"] == [] and "KeyError" in row["note"]


def test_without_quick_is_a_one_line_usage_error(tmp_path, capsys):
    assert main(["bench", "all", "--out", str(tmp_path / "all")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--quick" in err and "hours" in err
    assert not (tmp_path / "all").exists()
    assert main(["bench", "all", "--quick", "--only", "sim,nope", "--out", str(tmp_path / "all")]) == 2
    assert "nope" in capsys.readouterr().err and not (tmp_path / "all").exists()


def test_every_row_is_a_registered_command_run_with_its_default_seed():
    from cellsight.bench.disassembly_screws import FULL
    from cellsight.cli import bench
    from cellsight.cli.main import app  # noqa: F401  (registers the cells' bench commands)

    assert bench_all._SCREWS_FULL == FULL
    commands = typer.main.get_command(bench.app).commands
    for b in bench_all.BENCHES:
        params = {o: p for p in commands[b.name].params for o in p.opts}
        assert "--quick" in params and "--out" in params
        if "--seed" in b.args:
            seed = int(b.args[b.args.index("--seed") + 1])
            default = params["--seed"].default
            if default is None:  # tuberack-types: None means its EVAL_SEED
                from cellsight.bench.tuberack_types import EVAL_SEED as default
            assert seed == default, b.name
        else:
            assert "--seed" not in params, f"{b.name} has --seed: pass its default explicitly"
    for training in ("masknet-ablations", "yolo-baseline", "occupancy-finetune"):
        assert training not in bench_all.NAMES
