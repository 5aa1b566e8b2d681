"""The training loop: mixed-source batches, validation on named sets, best-weights export and
resuming."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from torch.utils.data import ConcatDataset

from zipmvs_ros.data.synthetic import make_sample
from zipmvs_ros.data.training_set import frames_to_item
from zipmvs_ros.errors import ConfigError
from zipmvs_ros.model.checkpoint import load_model, read_checkpoint
from zipmvs_ros.training.trainer import Trainer, TrainSettings, selection_score


def _items(seeds: list[int], views: int, hw: tuple[int, int] = (64, 80)) -> list[dict[str, torch.Tensor]]:
    out = []
    for seed in seeds:
        s = make_sample(seed, "object", hw, views)
        out.append(frames_to_item(s.frames, s.depth_min, s.depth_max))
    return out


def test_selection_score_is_the_mean_share_within_2pct() -> None:
    assert selection_score({"a": {"within_2pct": 0.2}, "b": {"within_2pct": 0.6}}) == 0.4
    assert selection_score({"a": {"within_2pct": float("nan")}, "b": {"within_2pct": 0.6}}) == 0.6
    assert selection_score({"a": {"within_2pct": 0.2}, "b": {"within_2pct": 0.6}}, ("a",)) == 0.2


def test_best_is_chosen_on_the_named_validation_sets_only(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    train = _items([1, 2], 2)
    val = {"pairs": _items([5], 2), "held_back": _items([6], 2)}
    with pytest.raises(ConfigError, match="middlebury, which are not validation sets.*pairs, held_back"):
        Trainer(tmp_path / "bad", train, val, TrainSettings(steps=1, batch_size=2, workers=0, select_on=("middlebury",)))
    settings = TrainSettings(steps=1, batch_size=2, lr=1e-3, workers=0, checkpoint_every=1, validate_every=1,
                             select_on=("pairs",))
    Trainer(tmp_path / "run", train, val, settings).run(progress=False)
    record = json.loads((tmp_path / "run" / "best.json").read_text())
    # The score is the named set's share alone; the mean over every set is logged beside it.
    assert record["score"] == record["pairs"]["within_2pct"]
    assert record["score_all"] == pytest.approx((record["pairs"]["within_2pct"] + record["held_back"]["within_2pct"]) / 2)


def test_train_validate_export_and_resume(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    two_view, three_view = _items([1, 2], 2), _items([3, 4], 3)
    train = ConcatDataset([two_view, three_view])  # parts differ in view count: one part per batch
    # Validation samples differ in size within a set (like Middlebury scenes).
    val = {"pairs": _items([5], 2) + _items([7], 2, (48, 72)), "triples": _items([6], 3)}
    settings = TrainSettings(steps=2, batch_size=2, lr=1e-3, workers=0, checkpoint_every=1, validate_every=1,
                             part_weights=(1.0, 1.0))
    export = tmp_path / "exported.pt"
    trainer = Trainer(tmp_path / "run", train, val, settings, export_best=export)
    before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    trainer.run(progress=False)
    assert trainer.step == 2
    assert any(not torch.equal(before[k], v) for k, v in trainer.model.state_dict().items())
    records = [json.loads(line) for line in (tmp_path / "run" / "val_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2]
    assert {"pairs", "triples"} <= set(records[0])
    best = json.loads((tmp_path / "run" / "best.json").read_text())
    assert best["score"] == max(r["score"] for r in records)
    meta = read_checkpoint(export)["metadata"]
    assert meta["step"] == best["step"] and set(meta["validation"]) == {"pairs", "triples"}
    load_model(export)  # a plain, strict-loadable checkpoint
    steps = [json.loads(line)["step"] for line in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
    assert steps == [1, 2]
    # Resume: a new Trainer on the same folder continues from step 2 with the kept best score.
    more = TrainSettings(steps=3, batch_size=2, lr=1e-3, workers=0, checkpoint_every=1, validate_every=10,
                         part_weights=(1.0, 1.0))
    again = Trainer(tmp_path / "run", train, val, more)
    assert again.step == 2 and again.best_score == best["score"]
    again.run(progress=False)
    assert again.step == 3
    # A run stopped between checkpoints logged steps it trains again on resume: those records
    # are dropped, so the logs hold each step once.
    log = tmp_path / "run" / "train_log.jsonl"
    log.write_text(log.read_text() + json.dumps({"step": 4, "loss": 1.0}) + "\n" + json.dumps({"step": 5, "loss": 1.0}) + "\n")
    resumed = Trainer(tmp_path / "run", train, val, TrainSettings(steps=4, batch_size=2, lr=1e-3, workers=0,
                                                                 checkpoint_every=1, validate_every=10, part_weights=(1.0, 1.0)))
    assert resumed.step == 3
    assert [json.loads(line)["step"] for line in log.read_text().splitlines()] == [1, 2, 3]
    resumed.run(progress=False)
    assert [json.loads(line)["step"] for line in log.read_text().splitlines()] == [1, 2, 3, 4]


def test_ablation_initialises_from_full_weights(tmp_path: Path) -> None:
    """A no-GDS model starts from full-model weights (GDS parameters ignored); a model with
    parameters the weights lack is refused."""
    import pytest

    from zipmvs_ros.errors import CheckpointError
    from zipmvs_ros.model.checkpoint import save_checkpoint
    from zipmvs_ros.model.config import ZipMVSConfig
    from zipmvs_ros.model.zipmvs import ZipMVS

    items = _items([1, 2], 2)
    settings = TrainSettings(steps=1, batch_size=2, workers=0)
    full = ZipMVS()
    save_checkpoint(tmp_path / "full.pt", full)
    ablated = Trainer(tmp_path / "a", items, None, settings, model_config=ZipMVSConfig(use_gds=False),
                      init_weights=tmp_path / "full.pt")
    kept = ablated.model.state_dict()
    assert not any(k.startswith("gds.") for k in kept)
    assert all(torch.equal(v, full.state_dict()[k]) for k, v in kept.items())
    save_checkpoint(tmp_path / "small.pt", ZipMVS(ZipMVSConfig(use_gds=False)))
    with pytest.raises(CheckpointError, match="lacks"):
        Trainer(tmp_path / "b", items, None, settings, init_weights=tmp_path / "small.pt")
    # A parameter of a layer this model has but without it (out3's bias of centred level-3
    # features) is never dropped silently: the weights need their own architecture flag.
    save_checkpoint(tmp_path / "biased.pt", ZipMVS(ZipMVSConfig(coarse_feature_bias=True)))
    with pytest.raises(CheckpointError, match="coarse_feature_bias"):
        Trainer(tmp_path / "c", items, None, settings, init_weights=tmp_path / "biased.pt")
    biased = Trainer(tmp_path / "d", items, None, settings, model_config=ZipMVSConfig(coarse_feature_bias=True),
                     init_weights=tmp_path / "biased.pt")
    assert biased.model.fpn.out3.bias is not None


def test_batchnorm_recalibration_pools_the_sources(tmp_path: Path) -> None:
    """Running statistics become the average over the recalibration batches of both parts,
    whatever the last training batches were; parameters are untouched."""
    torch.manual_seed(0)
    dark = _items([1, 2], 2)
    bright = _items([3, 4], 2)
    for item in bright:
        item["images"] = (item["images"] * 0.3 + 0.7).clamp(0, 1)
    train = ConcatDataset([dark, bright])
    settings = TrainSettings(steps=1, batch_size=2, workers=0, part_weights=(1.0, 1.0))
    trainer = Trainer(tmp_path / "run", train, None, settings)
    bn = next(m for m in trainer.model.modules() if isinstance(m, torch.nn.BatchNorm2d))
    params = {k: v.clone() for k, v in trainer.model.named_parameters()}
    trainer.recalibrate_batchnorm(6)
    assert bn.momentum == 0.1  # restored
    assert int(bn.num_batches_tracked) > 0 and not torch.allclose(bn.running_mean, torch.zeros_like(bn.running_mean))
    assert all(torch.equal(v, params[k]) for k, v in trainer.model.named_parameters())


def test_a_training_set_smaller_than_a_batch_still_trains(tmp_path: Path) -> None:
    """One scene to fine-tune on, batch 2: batches are drawn with replacement (drop_last would
    give empty epochs and a loop that never trains); an empty set is a clear error."""
    import pytest

    from zipmvs_ros.errors import ConfigError
    from zipmvs_ros.training.trainer import make_loader

    torch.set_num_threads(1)
    one = _items([5], 2)
    settings = TrainSettings(steps=2, batch_size=2, lr=1e-3, workers=0, checkpoint_every=10, validate_every=10)
    batch = next(iter(make_loader(one, settings, 0)))
    assert batch["images"].shape[0] == 2
    trainer = Trainer(tmp_path / "run", one, None, settings)
    trainer.run(progress=False)
    assert trainer.step == 2
    with pytest.raises(ConfigError, match="empty"):
        make_loader([], settings, 0)


def test_weight_average_is_validated_beside_the_raw_weights_and_resumed(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    train, val = _items([1, 2], 2), {"pairs": _items([5], 2)}
    settings = TrainSettings(steps=2, batch_size=2, lr=1e-3, workers=0, checkpoint_every=1, validate_every=2,
                             ema_decay=0.5)
    trainer = Trainer(tmp_path / "run", train, val, settings)
    start = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    trainer.run(progress=False)
    record = json.loads((tmp_path / "run" / "val_log.jsonl").read_text().splitlines()[-1])
    assert {"raw_score", "raw", "score", "pairs"} <= set(record) and "pairs" in record["raw"]
    # After two steps at decay 0.5 the average sits between the start and the trained weights.
    key = next(k for k, v in start.items() if v.is_floating_point() and not torch.equal(v, trainer.model.state_dict()[k]))
    avg, cur = trainer.ema.state_dict()[key], trainer.model.state_dict()[key]
    assert not torch.equal(avg, cur) and not torch.equal(avg, start[key])
    saved = read_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert torch.equal(saved["ema"][key], avg)
    best = read_checkpoint(tmp_path / "run" / "best.pt")
    assert torch.equal(best["state_dict"][key], avg)  # best.pt holds the average
    again = Trainer(tmp_path / "run", train, val, TrainSettings(steps=3, batch_size=2, lr=1e-3, workers=0,
                                                               checkpoint_every=1, validate_every=10, ema_decay=0.5))
    assert torch.equal(again.ema.state_dict()[key], avg)


def test_validation_does_not_shift_the_training_stream(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    class Augmented(torch.utils.data.Dataset):
        """Each draw brightened at random from the global RNG, as the real sets' augmentation."""

        def __init__(self, items: list[dict[str, torch.Tensor]]) -> None:
            self.items = items

        def __len__(self) -> int:
            return len(self.items)

        def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
            item = dict(self.items[i])
            item["images"] = item["images"] * (0.9 + 0.2 * torch.rand(()))
            return item

    train = ConcatDataset([Augmented(_items([1, 2], 2)), Augmented(_items([3, 4], 2))])
    val = {"pairs": _items([5], 2)}
    states = []
    for name, every, ema in (("often", 1, 0.9), ("once", 3, 0.0)):
        settings = TrainSettings(steps=3, batch_size=2, lr=1e-3, workers=0, checkpoint_every=10, validate_every=every,
                                 bn_recalibration_batches=1, ema_decay=ema, seed=4, part_weights=(1.0, 1.0))
        trainer = Trainer(tmp_path / name, train, val, settings)
        trainer.run(progress=False)
        states.append(trainer.model.state_dict())
    # Validating (BatchNorm batches drawn, augmented and run) after every step, with a weight
    # average scored too, leaves the trained weights exactly as validating only at the end.
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])


def test_frozen_batchnorm_keeps_the_running_statistics_and_trains_the_rest(tmp_path: Path) -> None:
    """With freeze_batchnorm the running statistics stay those of the start while the
    convolutions (and the norms' scale and shift) train; without it the same steps move them.
    Re-estimating the statistics before validation contradicts it: a clear error."""
    import pytest

    from zipmvs_ros.errors import ConfigError
    from zipmvs_ros.model.layers import batchnorm_layers

    torch.set_num_threads(1)
    train = _items([1, 2], 2)

    def run(name: str, freeze: bool) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], Trainer]:
        settings = TrainSettings(steps=2, batch_size=2, lr=1e-3, workers=0, checkpoint_every=10,
                                 freeze_batchnorm=freeze)
        trainer = Trainer(tmp_path / name, train, None, settings)
        before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
        trainer.run(progress=False)
        return before, trainer.model.state_dict(), trainer

    before, after, trainer = run("frozen", True)
    stats = [k for k in after if k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert stats and all(torch.equal(before[k], after[k]) for k in stats)
    convs = [k for k, _ in trainer.model.named_parameters() if k.endswith("weight")]
    assert any(not torch.equal(before[k], after[k]) for k in convs)
    assert all(not m.training for m in batchnorm_layers(trainer.model)) and trainer.model.training
    before, after, _ = run("free", False)
    assert any(not torch.equal(before[k], after[k]) for k in stats)
    with pytest.raises(ConfigError, match="freeze_batchnorm"):
        TrainSettings(freeze_batchnorm=True, bn_recalibration_batches=4).validate()


def test_validate_at_start_records_the_starting_weights(tmp_path: Path) -> None:
    """A step-0 record scores the weights the run starts from; best.pt starts as them and is
    replaced only by a checkpoint that scores higher."""
    torch.set_num_threads(1)
    train, val = _items([1, 2], 2), {"val": _items([5], 2)}
    settings = TrainSettings(steps=1, batch_size=2, lr=1e-3, workers=0, checkpoint_every=10, validate_every=1,
                             validate_at_start=True)
    trainer = Trainer(tmp_path / "run", train, val, settings)
    start = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    trainer.run(progress=False)
    records = [json.loads(line) for line in (tmp_path / "run" / "val_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [0, 1]
    best = json.loads((tmp_path / "run" / "best.json").read_text())
    assert best["score"] == max(r["score"] for r in records)
    kept = read_checkpoint(tmp_path / "run" / "best.pt")["state_dict"]
    same_as_start = all(torch.equal(kept[k], start[k]) for k in start)
    assert same_as_start == (best["step"] == 0)


def test_train_only_trains_the_named_modules_and_keeps_the_rest(tmp_path: Path) -> None:
    """train_only: the named modules' parameters move, every other parameter keeps its start
    value; a name that matches no parameter is a clear error (prefixes match whole names)."""
    import pytest

    from zipmvs_ros.errors import ConfigError

    torch.set_num_threads(1)
    settings = TrainSettings(steps=2, batch_size=2, lr=1e-3, workers=0, checkpoint_every=10,
                             train_only=("regularizers.1", "refine"))
    trainer = Trainer(tmp_path / "run", _items([1, 2], 2), None, settings)
    before = {k: v.clone() for k, v in trainer.model.named_parameters()}
    trainer.run(progress=False)
    moved = {k for k, v in trainer.model.named_parameters() if not torch.equal(before[k], v)}
    assert moved and all(k.startswith(("regularizers.1.", "refine.")) for k in moved)
    assert any(k.startswith("regularizers.1.") for k in moved) and any(k.startswith("refine.") for k in moved)
    with pytest.raises(ConfigError, match="regularizers.9"):
        Trainer(tmp_path / "bad", _items([1, 2], 2), None, TrainSettings(steps=1, train_only=("regularizers.9",)))
    with pytest.raises(ConfigError, match="regularizers.1x"):  # not a prefix of "regularizers.1.…"
        Trainer(tmp_path / "bad2", _items([1, 2], 2), None, TrainSettings(steps=1, train_only=("regularizers.1x",)))
