"""``wecs-experiment`` (wecs_experiments.cli, .report, .figures): parser, bad input, a short
end-to-end run."""

from __future__ import annotations

import json
import math
import pathlib
import sys
import types
from typing import Any

import pytest

from wecs_experiments import cli
from wecs_experiments.report import (
    PAPER_FIGURES,
    RESULT_KEYS,
    improvement_pct,
    render_report,
    write_results,
)
from wecs_service.control.laws import PIDGains
from wecs_service.scenario import load_scenario

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGURE_SUFFIXES = ("speed", "x_error", "y_error", "heading_error", "path", "comparison")


def _strict_json(path: pathlib.Path) -> Any:
    """json.load that rejects NaN/Infinity (not valid JSON)."""

    def reject(token: str) -> None:
        raise ValueError(f"invalid JSON constant {token}")

    return json.loads(path.read_text(), parse_constant=reject)


def _metrics(**overrides: float | bool) -> dict[str, float | bool]:
    m: dict[str, float | bool] = {k: 1.0 for k in RESULT_KEYS}
    m["stable"] = True
    m["rmse_x_mm"] = 2.0
    m.update(overrides)
    return m


# --- parser ----------------------------------------------------------------------------


def test_parser_defaults() -> None:
    args = cli.build_parser().parse_args([])
    assert args.scenario is None  # -> all built-ins
    assert args.controllers is None  # -> all four
    assert args.out is None and cli.DEFAULT_OUT == pathlib.Path("out")
    assert args.seed is None and args.duration is None and args.tune is None
    assert not args.no_figures and not args.quiet


def test_parser_values() -> None:
    args = cli.build_parser().parse_args(
        ["--scenario", "step", "--scenario", "x.toml", "--controllers", " smc ,smc-so,smc",
         "--out", "d", "--seed", "7", "--duration", "2.5", "--no-figures", "--quiet"])
    assert args.scenario == ["step", "x.toml"]
    assert args.controllers == ("smc", "smc-so")
    assert args.out == pathlib.Path("d")
    assert (args.seed, args.duration, args.no_figures, args.quiet) == (7, 2.5, True, True)
    assert cli.build_parser().parse_args(["--tune", "pid"]).tune == "pid"


@pytest.mark.parametrize("argv, fragment", [
    (["--controllers", "pid,lqr"], "'lqr'"),
    (["--controllers", ","], "no controller"),
    (["--duration", "-1"], "> 0"),
    (["--duration", "0"], "> 0"),
    (["--duration", "nan"], "> 0"),
    (["--duration", "abc"], "number"),
    (["--seed", "-3"], ">= 0"),
    (["--tune", "smc"], "invalid choice"),
])
def test_parser_errors_one_line(argv: list[str], fragment: str,
                                capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.build_parser().parse_args(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("wecs-experiment: error: ")
    assert fragment in err


# --- bad input: exit 2, one line, nothing written -----------------------------------------


def _run_bad(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    rc = cli.main(argv)
    captured = capsys.readouterr()
    assert rc == 2
    assert captured.err.count("\n") == 1, captured.err
    assert captured.err.startswith("wecs-experiment: error: ")
    assert captured.out == ""
    return captured.err


def _bad_toml(tmp_path: pathlib.Path, name: str, text: str) -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize("case, fragment", [
    ("missing", "file not found"),
    ("bad_toml", "invalid TOML"),
    ("unknown_key", "unknown key"),
    ("negative_duration", "> 0"),
    ("unknown_controller", "unknown controller 'lqr'; valid: pid, pid-tuned, smc, smc-so"),
    ("short_duration", "speed step"),
    ("duplicate", "two scenarios"),
])
def test_bad_input_writes_nothing(case: str, fragment: str, tmp_path: pathlib.Path,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    scenario = {
        "missing": str(tmp_path / "nope.toml"),
        "bad_toml": _bad_toml(tmp_path, "a.toml", "name = 'x'\nduration_s = = 3\n"),
        "unknown_key": _bad_toml(tmp_path, "b.toml", "name = 'x'\n[reference]\nspeeed_mps = 1\n"),
        "short_duration": _bad_toml(tmp_path, "c.toml", "[reference]\nstart_time_s = 1.0\n"),
    }.get(case, "step")
    argv = ["--scenario", scenario, "--controllers", "smc", "--out", str(out), "--quiet"]
    if case == "negative_duration":
        argv += ["--duration", "-2"]
    elif case == "unknown_controller":
        argv[3] = "smc,lqr"
    elif case == "short_duration":
        argv += ["--duration", "0.5"]  # the step is at 1.0 s
    elif case == "duplicate":
        argv += ["--scenario", "step"]
    err = _run_bad(argv, capsys)
    assert fragment in err
    assert not out.exists()


def test_out_is_existing_file(tmp_path: pathlib.Path,
                              capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "results"
    out.write_text("keep me")
    err = _run_bad(["--scenario", "step", "--controllers", "smc", "--duration", "1",
                    "--out", str(out), "--quiet"], capsys)
    assert "existing file" in err
    assert out.read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results"]


def test_out_under_a_file(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "f").write_text("")
    err = _run_bad(["--controllers", "smc", "--out", str(tmp_path / "f" / "sub"), "--quiet"],
                   capsys)
    assert "not a directory" in err


def test_explicit_pid_tuned_without_gains(tmp_path: pathlib.Path,
                                          monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    def missing() -> None:
        raise FileNotFoundError("no such file")

    monkeypatch.setattr(cli.walking, "load_tuned_pid", missing)
    out = tmp_path / "out"
    err = _run_bad(["--scenario", "step", "--controllers", "pid-tuned", "--out", str(out)],
                   capsys)
    assert "pid-tuned" in err and "--tune pid" in err
    assert not out.exists()


def test_tune_with_controllers_is_an_error(tmp_path: pathlib.Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    err = _run_bad(["--tune", "pid", "--controllers", "smc", "--out", str(tmp_path / "o")],
                   capsys)
    assert "--controllers" in err


# --- --tune pid wiring ------------------------------------------------------------------


def test_tune_missing_module(tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch,
                             capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "wecs_experiments.tune", None)  # import -> ImportError
    out = tmp_path / "o"
    rc = cli.main(["--tune", "pid", "--scenario", "step", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1
    assert err.count("\n") == 1 and err.startswith("wecs-experiment: error: --tune pid")
    assert not out.exists()


def test_tune_calls_tune_module(tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch,
                                capsys: pytest.CaptureFixture[str]) -> None:
    calls: dict[str, Any] = {}
    fake = types.ModuleType("wecs_experiments.tune")

    def tune_pid(scenarios: list[Any], *, progress: Any = None,
                 duration_s: float = 12.0) -> dict[str, Any]:
        calls["scenarios"], calls["duration_s"] = scenarios, duration_s
        if progress is not None:
            progress(1)
        return {"gains": {"speed": {"kp": 1.0, "ki": 0.5, "kd": 0.0}}}

    def write_tuned(result: dict[str, Any], path: pathlib.Path) -> None:
        pathlib.Path(path).write_text(json.dumps(result))

    shipped = tmp_path / "shipped.json"
    fake.tune_pid = tune_pid  # type: ignore[attr-defined]
    fake.write_tuned = write_tuned  # type: ignore[attr-defined]
    fake.SHIPPED_PATH = shipped  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "wecs_experiments.tune", fake)
    out = tmp_path / "o"
    rc = cli.main(["--tune", "pid", "--scenario", "step", "--seed", "5", "--duration", "3",
                   "--out", str(out), "--quiet"])
    assert rc == 0
    assert [s.name for s in calls["scenarios"]] == ["step"]
    assert calls["scenarios"][0].seed == 5 and calls["duration_s"] == 3.0
    assert json.loads((out / "pid_tuned.json").read_text())["gains"]["speed"]["kp"] == 1.0
    assert "pid_tuned.json" in capsys.readouterr().out
    assert not shipped.exists()
    # without --out: the shipped file (tune.SHIPPED_PATH)
    assert cli.main(["--tune", "pid", "--scenario", "curve", "--quiet"]) == 0
    assert json.loads(shipped.read_text())["gains"]["speed"]["ki"] == 0.5
    assert calls["duration_s"] == 12.0


# --- report.py on its own ---------------------------------------------------------------


def test_write_results_nan_is_null(tmp_path: pathlib.Path) -> None:
    path = tmp_path / "results.json"
    write_results(path, "step", 2, 1, {
        "smc-so": _metrics(settling_time_s=math.nan, mae_x_mm=math.inf),
        "pid": _metrics(stable=False),
    })
    data = _strict_json(path)
    assert list(data) == ["scenario", "duration_s", "seed", "controllers"]
    assert data["duration_s"] == 2.0 and isinstance(data["duration_s"], float)
    assert list(data["controllers"]) == ["pid", "smc-so"]  # the paper's order
    so = data["controllers"]["smc-so"]
    assert list(so)[: len(RESULT_KEYS)] == list(RESULT_KEYS)
    assert so["settling_time_s"] is None and so["mae_x_mm"] is None
    assert so["rmse_x_mm"] == 2.0
    assert data["controllers"]["pid"]["stable"] is False
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]  # no temp file left


def test_improvement_pct() -> None:
    assert improvement_pct(2.0, 1.0) == pytest.approx(50.0)
    assert improvement_pct(1.0, 2.0) == pytest.approx(-100.0)
    assert improvement_pct(0.0, 1.0) is None
    assert improvement_pct(math.nan, 1.0) is None
    assert improvement_pct(1.0, math.nan) is None


def test_render_report_paper_rows_and_na() -> None:
    text = render_report("curve", 25.0, 2, {"pid": _metrics(mae_x_mm=0.0),
                                            "smc": _metrics(), "smc-so": _metrics()},
                         command="wecs-experiment --scenario curve")
    assert "Fig. 7" in text and "18.36" in text and "Fig. 10" in text
    assert "SMC-SO within the paper's simulation figures" in text
    assert "| `pid` (ours) | +0.0 % | n/a | +0.0 % | +0.0 % |" in text
    assert "wecs-experiment --scenario curve" in text
    assert "wecs_experiments/metrics.py" in text
    other = render_report("hill", 5.0, 0, {"smc": _metrics()}, command="c")
    assert "paper" not in other.split("## Improvement")[0].lower()
    assert "| `smc` (ours) | n/a | n/a | n/a | n/a |" in other  # no smc-so run
    assert set(PAPER_FIGURES) == {"step", "curve"}


# --- end to end -------------------------------------------------------------------------


def test_end_to_end_step(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "exp"
    rc = cli.main(["--scenario", "step", "--controllers", "smc,smc-so", "--duration", "2",
                   "--out", str(out), "--quiet"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    data = _strict_json(out / "results.json")
    seed = load_scenario("step").seed
    assert (data["scenario"], data["duration_s"], data["seed"]) == ("step", 2.0, seed)
    assert list(data["controllers"]) == ["smc", "smc-so"]
    for entry in data["controllers"].values():
        for key in RESULT_KEYS:
            assert key in entry
            value = entry[key]
            if key == "stable":
                assert isinstance(value, bool)
            else:
                assert value is None or isinstance(value, float)
    report = (out / "report.md").read_text()
    assert "| controller | settling s | MAE X mm |" in report
    assert "| `smc-so` |" in report
    assert "Fig. 6" in report and "12.66" in report and "17.88" in report
    assert "SMC-SO within the paper's simulation figures (Fig. 6): settling " in report
    assert "--duration 2" in report
    for suffix in FIGURE_SUFFIXES:
        png = out / f"step_{suffix}.png"
        assert png.stat().st_size > 1000
        assert png.read_bytes()[:8] == PNG_MAGIC
        assert png.name in report
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    assert "smc-so" in captured.out and str(out / "results.json") in captured.out


def test_end_to_end_two_scenarios(tmp_path: pathlib.Path,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "exp"
    rc = cli.main(["--scenario", "step", "--scenario", "curve", "--controllers", "smc",
                   "--duration", "1", "--out", str(out), "--quiet", "--no-figures",
                   "--seed", "4"])
    assert rc == 0, capsys.readouterr().err
    for name in ("step", "curve"):
        data = _strict_json(out / name / "results.json")
        assert data["scenario"] == name and data["seed"] == 4
        assert (out / name / "report.md").is_file()
    assert not list(out.rglob("*.png"))
    index = (out / "report.md").read_text()
    assert "(step/report.md)" in index and "(curve/report.md)" in index
    assert not (out / "results.json").exists()



def test_pid_tuned_uses_loaded_gains(tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    gains = {"speed": PIDGains(2.0, 1.0, 0.0), "heading": PIDGains(5.0, 1.0, 0.0)}
    monkeypatch.setattr(cli.walking, "load_tuned_pid", lambda: gains)
    out = tmp_path / "o"
    assert cli.main(["--scenario", "step", "--controllers", "pid-tuned", "--duration", "1",
                     "--out", str(out), "--quiet", "--no-figures"]) == 0
    assert list(_strict_json(out / "results.json")["controllers"]) == ["pid-tuned"]
    assert "pid-tuned" in capsys.readouterr().out


def test_via_can_matches_direct(tmp_path: pathlib.Path) -> None:
    """``--via-can`` runs the service core and vehicle node over a virtual bus; its metrics
    agree with the direct run to the protocol's quantisation (see can_runner's docstring:
    each mae within 3 % or 0.1 mm)."""
    common = ["--scenario", "step", "--controllers", "smc-so", "--duration", "2",
              "--no-figures", "--quiet"]
    assert cli.main([*common, "--out", str(tmp_path / "direct")]) == 0
    assert cli.main([*common, "--via-can", "--out", str(tmp_path / "can")]) == 0
    direct = json.loads((tmp_path / "direct" / "results.json").read_text())
    can = json.loads((tmp_path / "can" / "results.json").read_text())
    for key in ("mae_x_mm", "mae_longitudinal_mm"):
        a = direct["controllers"]["smc-so"][key]
        b = can["controllers"]["smc-so"][key]
        assert abs(a - b) <= max(0.1, 0.03 * abs(a)), (key, a, b)
