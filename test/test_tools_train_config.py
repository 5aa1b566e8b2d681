"""Tests of run configs: zipmvs-train --config FILE (tools/run_config.py, tools/train.py)."""
from __future__ import annotations

import argparse
import hashlib
import logging
import lzma
import shutil
import subprocess
from pathlib import Path

import pytest

from zipmvs_ros.errors import ConfigError
from zipmvs_ros.tools import train
from zipmvs_ros.tools.run_config import dump_config, options_to_config, parse_with_config

REPO = Path(__file__).resolve().parents[1]

#: The flags of a real run (crop192), every kind of option: sizes, a mix, nargs=2, flags, paths.
CROP192 = [
    "--run-dir", "runs/crop192", "--init", "runs/crop192/init.pt", "--processes", "2",
    "--steps", "2400", "--lr", "7.5e-5", "--batch-size", "4", "--size", "384x512", "--crop", "192x256",
    "--scale-range", "0.7", "1.0", "--train-scenes", "400", "--val-scenes", "12", "--val-size", "256x320",
    "--cache-dir", "runs/mixed/cache", "--middlebury", "../shared/data/middlebury_eval3_q",
    "--sevenscenes", "../shared/data/sevenscenes_seq", "--sevenscenes-val", "8",
    "--mix", "synthetic=0.5,middlebury=0.25,sevenscenes=0.25", "--bn-recalibrate", "40", "--validate-every", "400",
    "--checkpoint-every", "50", "--workers", "1", "--threads", "1", "--seed", "13", "--no-progress", "--gds-choice-loss",
]
#: Options the run above leaves at their defaults, set to something else.
OTHERS = ["--no-gds", "--no-synthetic", "--no-augment", "--ddr-spacing", "fixed", "--mvsnet", "a/b", "--mvsnet", "c",
          "--export", "out/w.pt", "--export-best", "out/best.pt", "--family", "space", "-v",
          "--loss-weights", "refined=4,level3=0.25", "--train-only", "regularizers.1,refine", "--freeze-batchnorm",
          "--validate-start"]


def _options(ns: argparse.Namespace) -> dict:
    out = dict(vars(ns))
    out.pop("config")
    return out


def _write(tmp_path: Path, mapping: dict, name: str = "config.yaml") -> Path:
    path = tmp_path / name
    path.write_text(dump_config(mapping, "a test config"))
    return path


@pytest.mark.parametrize("flags", [CROP192, CROP192 + OTHERS, ["--run-dir", "r"]], ids=["crop192", "all", "defaults"])
def test_config_round_trips_to_the_flags_options(tmp_path: Path, flags: list[str]) -> None:
    from_flags = train.parse_run(flags).options
    mapping = options_to_config(train.build_parser(), from_flags, train.FORMATTERS)
    assert set(mapping) == {a.option_strings[-1][2:] for a in train.build_parser()._actions
                            if a.option_strings[-1] not in ("--help", "--config")}  # every option, nothing else
    path = _write(tmp_path, mapping)
    assert path.read_text().startswith("# a test config\n")
    run = train.parse_run(["--config", str(path)])
    assert _options(run.options) == _options(from_flags)
    assert run.path == path and run.options.config == path and run.extras == {}


def test_flags_override_the_file(tmp_path: Path) -> None:
    mapping = options_to_config(train.build_parser(), train.parse_run(CROP192 + OTHERS).options, train.FORMATTERS)
    path = _write(tmp_path, mapping)
    args = train.parse_run(["--config", str(path), "--steps", "10", "--mvsnet", "x", "--crop", "64x64"]).options
    assert args.steps == 10 and args.crop == (64, 64)
    assert args.mvsnet == [Path("x")]  # a repeatable option given on the command line replaces the file's list
    assert args.lr == 7.5e-5 and args.no_gds is True and args.mix == {"synthetic": 0.5, "middlebury": 0.25,
                                                                        "sevenscenes": 0.25}


def test_a_partial_file_leaves_the_rest_at_the_defaults(tmp_path: Path) -> None:
    path = _write(tmp_path, {"run-dir": "runs/x", "steps": 7, "scale-range": [0.5, 1.0], "no-gds": True})
    args = train.parse_run(["--config", str(path)]).options
    defaults = train.parse_run(["--run-dir", "runs/x"]).options
    assert (args.steps, args.scale_range, args.no_gds) == (7, [0.5, 1.0], True)
    assert {k: v for k, v in _options(args).items() if k not in ("steps", "scale_range", "no_gds")} == \
        {k: v for k, v in _options(defaults).items() if k not in ("steps", "scale_range", "no_gds")}


@pytest.mark.parametrize("mapping, message", [
    ({"run-dir": "r", "batch_size": 4}, "unknown option 'batch_size' (did you mean batch-size?)"),
    ({"run-dir": "r", "learning-rate": 0.1}, "unknown option 'learning-rate'"),
    ({"run-dir": "r", "no-gds": "yes"}, "'no-gds' is a flag, give true or false"),
    ({"run-dir": "r", "scale-range": 0.7}, "'scale-range' takes a list of values"),
    ({"run-dir": "r", "steps": [1, 2]}, "'steps' takes one value"),
    ({"run-dir": "r", "steps": None}, "'steps' cannot be null"),
    ({"run-dir": "r", "crop": "12x"}, "argument --crop: size must look like 256x320"),
    ({"run-dir": "r", "ddr-spacing": "learned"}, "argument --ddr-spacing: invalid choice"),
])
def test_bad_files_are_refused_with_a_clear_error(tmp_path: Path, mapping: dict, message: str) -> None:
    path = _write(tmp_path, mapping)
    with pytest.raises(ConfigError) as err:
        train.parse_run(["--config", str(path)])
    assert message in str(err.value) and str(path) in str(err.value)


def test_main_refuses_an_unknown_key_before_any_work(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = _write(tmp_path, {"run-dir": str(tmp_path / "run"), "stpes": 10})
    with caplog.at_level(logging.ERROR):
        assert train.main(["--config", str(path)]) == 1
    assert "unknown option 'stpes' (did you mean steps?)" in caplog.text
    assert not (tmp_path / "run").exists()


def test_not_a_mapping_or_not_yaml(tmp_path: Path) -> None:
    for text in ("- a\n- b\n", "steps: [1,\n"):
        (tmp_path / "c.yaml").write_text(text)
        with pytest.raises(ConfigError, match="c.yaml"):
            train.parse_run(["--config", str(tmp_path / "c.yaml")])
    with pytest.raises(ConfigError, match="cannot read config"):
        train.parse_run(["--config", str(tmp_path / "missing.yaml")])


def test_run_dir_is_required_somewhere(tmp_path: Path) -> None:
    path = _write(tmp_path, {"steps": 5})
    with pytest.raises(SystemExit) as exit_info:
        train.parse_run(["--config", str(path)])
    assert exit_info.value.code == 2
    assert train.parse_run(["--config", str(path), "--run-dir", "r"]).options.run_dir == Path("r")


def test_an_option_added_to_the_parser_is_covered_without_other_code(tmp_path: Path) -> None:
    def parser() -> argparse.ArgumentParser:
        p = train.build_parser()
        p.add_argument("--new-weight", type=float, default=0.25)
        p.add_argument("--new-flag", action="store_true")
        return p

    flags = ["--run-dir", "r", "--new-weight", "0.5", "--new-flag"]
    from_flags = parse_with_config(parser, flags).options
    mapping = options_to_config(parser(), from_flags, train.FORMATTERS)
    assert mapping["new-weight"] == 0.5 and mapping["new-flag"] is True
    back = parse_with_config(parser, ["--config", str(_write(tmp_path, mapping))]).options
    assert _options(back) == _options(from_flags)


def test_a_custom_type_without_formatter_is_named() -> None:
    def parser() -> argparse.ArgumentParser:
        p = train.build_parser()
        p.add_argument("--odd", type=lambda s: s[::-1], default="x")
        return p

    with pytest.raises(ConfigError, match="--odd"):
        options_to_config(parser(), parse_with_config(parser, ["--run-dir", "r"]).options, train.FORMATTERS)


@pytest.mark.parametrize("path", sorted((REPO / "docs" / "training").glob("*/config.yaml")), ids=lambda p: p.parent.name)
def test_committed_run_configs_parse(path: Path) -> None:
    run = train.parse_run(["--config", str(path)])
    assert run.options.run_dir == Path("runs") / path.parent.name or path.parent.name == "mixed1"
    spec = run.extras.get(train.INIT_WEIGHTS)
    if spec is not None:
        assert set(spec) == {"commit", "path", "sha256"} and len(spec["commit"]) == 40 and len(spec["sha256"]) == 64
        assert run.options.init is not None


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, check=True).stdout.strip()


@pytest.mark.skipif(shutil.which("git") is None, reason="needs the git command")
def test_init_weights_are_fetched_by_commit_and_checked_by_hash(tmp_path: Path) -> None:
    repo = tmp_path / "repo"
    (repo / "w").mkdir(parents=True)
    _git(repo, "init", "-q")
    (repo / "w" / "a.pt").write_bytes(b"weights v1")
    _git(repo, "add", "w/a.pt")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "v1")
    commit = _git(repo, "rev-parse", "HEAD")
    (repo / "w" / "a.pt").write_bytes(b"weights v2, not the ones the run started from")
    spec = {"commit": commit, "path": "w/a.pt", "sha256": hashlib.sha256(b"weights v1").hexdigest()}
    init = tmp_path / "run" / "init.pt"
    train.fetch_init_weights(init, spec, repo)
    assert init.read_bytes() == b"weights v1"
    train.fetch_init_weights(init, spec, repo)  # present: only checked
    init.write_bytes(b"something else")
    with pytest.raises(ConfigError, match="remove the file to fetch it again"):
        train.fetch_init_weights(init, spec, repo)
    init.unlink()
    with pytest.raises(ConfigError, match="git show 0000000:w/a.pt failed"):
        train.fetch_init_weights(init, {**spec, "commit": "0000000"}, repo)
    with pytest.raises(ConfigError, match="init is not"):
        train.fetch_init_weights(None, spec, repo)
    with pytest.raises(ConfigError, match="sha256"):
        train.fetch_init_weights(init, {"commit": commit, "path": "w/a.pt"}, repo)


def test_an_unfinished_runs_committed_state_seeds_an_empty_run_dir(tmp_path: Path) -> None:
    committed = tmp_path / "docs" / "run"
    committed.mkdir(parents=True)
    (committed / "checkpoint.pt").write_bytes(b"ckpt")
    (committed / "best.json").write_text("{}")
    (committed / "train_log.jsonl.xz").write_bytes(lzma.compress(b'{"step": 1}\n'))
    run_dir = tmp_path / "runs" / "run"
    assert train.seed_from_committed_state(committed, run_dir)
    assert (run_dir / "checkpoint.pt").read_bytes() == b"ckpt" and (run_dir / "best.json").read_text() == "{}"
    assert (run_dir / "train_log.jsonl").read_text() == '{"step": 1}\n'
    (run_dir / "checkpoint.pt").write_bytes(b"newer")
    assert not train.seed_from_committed_state(committed, run_dir)  # a local run folder wins
    assert (run_dir / "checkpoint.pt").read_bytes() == b"newer"
    assert not train.seed_from_committed_state(tmp_path / "runs", tmp_path / "elsewhere")  # nothing committed


def test_the_run_dirs_config_resumes_with_the_same_options(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    flags = [*CROP192[2:], "--run-dir", str(tmp_path / "run")]
    run = train.parse_run(flags)
    written = train.write_run_config(run)
    assert written == tmp_path / "run" / "config.yaml"
    again = train.parse_run(["--config", str(written)])
    assert _options(again.options) == _options(run.options)
    with caplog.at_level(logging.WARNING):
        train.write_run_config(train.parse_run(["--config", str(written), "--steps", "3000"]))
    assert "steps 2400 -> 3000" in caplog.text


def test_interpolate_reads_a_runs_data_options_from_its_config(tmp_path: Path) -> None:
    from zipmvs_ros.tools import interpolate

    path = REPO / "docs" / "training" / "crop192" / "config.yaml"
    args = interpolate.parse_args(["--config", str(path), "--run-dir", str(tmp_path / "i"), "--a", "a.pt",
                                   "--b", "b.pt", "c.pt"])
    assert args.crop == (192, 256) and args.bn_recalibrate == 40 and args.train_scenes == 400
    assert args.mix == {"synthetic": 0.5, "middlebury": 0.25, "sevenscenes": 0.25}
    assert args.run_dir == tmp_path / "i" and args.b == [Path("b.pt"), Path("c.pt")]
    with pytest.raises(SystemExit):
        interpolate.parse_args(["--config", str(path)])  # --a and --b are required


@pytest.mark.skipif(shutil.which("git") is None, reason="needs the git command")
def test_main_stops_when_the_initial_weights_cannot_be_had(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = _write(tmp_path, {"run-dir": str(tmp_path / "run"), "init": str(tmp_path / "init.pt"),
                             train.INIT_WEIGHTS: {"commit": "0" * 40, "path": "zipmvs_ros/weights/zipmvs.pt",
                                                  "sha256": "0" * 64}})
    with caplog.at_level(logging.ERROR):
        assert train.main(["--config", str(path)]) == 1
    assert "git show " + "0" * 40 in caplog.text
    assert not (tmp_path / "run").exists() and not (tmp_path / "init.pt").exists()


def test_loss_weights_reweight_the_named_depth_terms_only() -> None:
    args = train.parse_run(["--run-dir", "r", "--loss-weights", "refined=4,level1=1.5", "--slot-loss", "0.1"]).options
    weights = train._loss_weights(args)
    assert (weights.refined, weights.level1, weights.slot1) == (4.0, 1.5, 0.1)
    assert (weights.level3, weights.level2) == (0.5, 1.0)  # unnamed terms keep their defaults
    for bad in ("slot1=1", "refined=-1", "refined=x", "refined=nan"):
        with pytest.raises(SystemExit):
            train.parse_run(["--run-dir", "r", "--loss-weights", bad])
    assert weights.fine_reachable_only is False and weights.fine_inlier_band == 0.0
    both = train._loss_weights(train.parse_run(["--run-dir", "r", "--fine-reachable-only",
                                                "--fine-inlier-band", "0.05"]).options)
    assert both.fine_reachable_only is True and both.fine_inlier_band == 0.05


def test_interval_cap_comes_from_the_flag_else_the_initial_weights(tmp_path: Path) -> None:
    from zipmvs_ros.model.checkpoint import save_checkpoint
    from zipmvs_ros.model.config import ZipMVSConfig
    from zipmvs_ros.model.zipmvs import ZipMVS

    capped = save_checkpoint(tmp_path / "capped.pt", ZipMVS(ZipMVSConfig(interval_cap=1.25, interval_cap_px=90.0)))
    plain = save_checkpoint(tmp_path / "plain.pt", ZipMVS())
    biased = save_checkpoint(tmp_path / "biased.pt", ZipMVS(ZipMVSConfig(coarse_feature_bias=True)))

    def caps(*flags: str) -> dict:
        fields = train._inherited_config(train.parse_run(["--run-dir", "r", *flags]).options)
        return {k: v for k, v in fields.items() if k.startswith("interval_cap")}

    assert caps() == {"interval_cap": 0.0, "interval_cap_px": 0.0}
    # Fine-tuning weights that carry caps keeps them.
    assert caps("--init", str(capped)) == {"interval_cap": 1.25, "interval_cap_px": 90.0}
    assert caps("--init", str(plain)) == {"interval_cap": 0.0, "interval_cap_px": 0.0}
    # A flag wins over the checkpoint, for its own cap only.
    assert caps("--init", str(capped), "--interval-cap", "0") == {"interval_cap": 0.0, "interval_cap_px": 90.0}
    assert caps("--interval-cap-px", "100") == {"interval_cap": 0.0, "interval_cap_px": 100.0}
    # The level-3 output bias is a parameter of the weights: it comes with them.
    inherit = lambda *flags: train._inherited_config(train.parse_run(["--run-dir", "r", *flags]).options)  # noqa: E731
    assert inherit("--init", str(biased))["coarse_feature_bias"] is True
    assert inherit("--init", str(plain))["coarse_feature_bias"] is False and inherit()["coarse_feature_bias"] is False
