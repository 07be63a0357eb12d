"""Training batches: window, cut, masks, augmentation; the simulated DataModule's splits."""

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from datamodules import Flight, SimDataModule
from datamodules.flight_datamodule import _EvalBatches, _RandomWindows
from datamodules.flights import GridFlights
from datamodules.windows import Augmentation, WindowSampler


def _line_flights(lengths, dim=3, dt=0.01):
    """Flights whose value at step k is k (every axis): windows reveal their offsets."""
    return [Flight(np.arange(n) * dt, np.repeat(np.arange(n, dtype=float)[:, None], dim, 1))
            for n in lengths]


def test_windows_have_the_horizon_and_consistent_masks():
    grid = GridFlights.from_flights(_line_flights([50, 8, 20]), 0.01, 10)
    sampler = WindowSampler(grid, 10, Augmentation())
    gen = torch.Generator().manual_seed(0)
    batch = sampler.sample(torch.tensor([0, 1, 2] * 20), gen)
    assert batch["values"].shape == (60, 10, 3) and batch["mask"].shape == (60, 10)
    steps = torch.arange(10)
    assert (batch["input_mask"] == (batch["mask"] & (steps < batch["cut"][:, None]))).all()
    assert (batch["inputs"] == batch["values"] * batch["input_mask"][..., None]).all()
    # the 8-step flight: window at 0, steps 8 and 9 unobserved, cut < 8
    short = batch["mask"][1::3]
    assert (short[:, :8]).all() and not short[:, 8:].any()
    assert (batch["cut"][1::3] < 8).all()
    # the 50-step flight: random starts, consecutive values inside the window
    long_vals = batch["values"][0::3, :, 0]
    assert (torch.diff(long_vals, dim=1) == 1).all()
    assert len(set(long_vals[:, 0].tolist())) > 3 and long_vals[:, 0].max() <= 40


def test_fixed_windows_start_at_zero_and_cut_where_told():
    grid = GridFlights.from_flights(_line_flights([30, 30]), 0.01, 10)
    batch = WindowSampler(grid, 10, Augmentation()).sample(
        torch.tensor([0, 1]), torch.Generator(), random_start=False, cut=4, augment=False)
    assert (batch["values"][:, 0, 0] == 0).all()
    assert batch["input_mask"].sum(1).tolist() == [4, 4]


def test_missing_rate_drops_given_observations_only():
    grid = GridFlights.from_flights(_line_flights([100] * 4), 0.01, 100)
    sampler = WindowSampler(grid, 100, Augmentation(missing_rate=0.3))
    batch = sampler.sample(torch.arange(4).repeat(50), torch.Generator().manual_seed(1))
    assert batch["mask"].all()  # the targets keep every observation
    past = torch.arange(100) < batch["cut"][:, None]
    kept = batch["input_mask"].sum() / past.sum()
    assert float(kept) == pytest.approx(0.7, abs=0.03)


def test_outliers_replace_given_values_within_the_range():
    grid = GridFlights.from_flights(_line_flights([100] * 4), 0.01, 100)
    aug = Augmentation(outlier_rate=0.2, outlier_low=(-5.0,) * 3, outlier_high=(-4.0,) * 3)
    batch = WindowSampler(grid, 100, aug).sample(torch.arange(4).repeat(20),
                                                 torch.Generator().manual_seed(2))
    given = batch["input_mask"]
    changed = given & (batch["inputs"][..., 0] != batch["values"][..., 0])
    assert float(changed.sum() / given.sum()) == pytest.approx(0.2, abs=0.03)
    out = batch["inputs"][changed]
    assert ((out >= -5) & (out <= -4)).all()


def test_rotation_and_translation_are_rigid():
    flights = [Flight(np.arange(20) * 0.01, np.random.default_rng(0).normal(size=(20, 3)))]
    grid = GridFlights.from_flights(flights, 0.01, 20)
    aug = Augmentation(rotation_deg=45.0, translation=(0.6, 0.8, 0.0))
    batch = WindowSampler(grid, 20, aug).sample(torch.zeros(8, dtype=torch.long),
                                                torch.Generator().manual_seed(3))
    orig = grid.values[0]
    for moved in batch["values"]:
        # distances between points are unchanged, heights are unchanged
        torch.testing.assert_close(torch.cdist(moved, moved), torch.cdist(orig, orig),
                                   atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(moved[:, 2], orig[:, 2])


@pytest.mark.parametrize("kwargs", [{"missing_rate": 1.0}, {"outlier_rate": -0.1},
                                    {"rotation_deg": 400}, {"translation": (float("nan"), 0, 0)},
                                    {"translation": (float("inf"), 0, 0)},
                                    {"translation": (-0.1, 0, 0)}])
def test_bad_augmentation_is_rejected(kwargs):
    with pytest.raises(ValueError):
        Augmentation(**kwargs)


def test_sim_datamodule_splits_scales_and_batches():
    dm = SimDataModule(n_train=50, n_test=10, batch_size=8, windows_per_epoch=32, seed=1)
    dm.setup("fit")
    assert (len(dm.train_flights), len(dm.val_flights), len(dm.test_flights)) == (45, 5, 10)
    spec = dm.spec
    assert spec.n_steps == 216 and spec.dim == 3 and spec.dt == pytest.approx(1 / 180)
    pos = np.concatenate([f.positions for f in dm.train_flights])
    np.testing.assert_allclose(spec.loc, pos.mean(0), rtol=1e-6)
    batches = list(dm.train_dataloader())
    assert len(batches) == 4 and batches[0]["values"].shape == (8, 216, 3)
    val = next(iter(dm.val_dataloader()))
    assert val["values"].shape == (5, 216, 3)
    # same seed, same data; the test flights do not depend on n_train
    dm2 = SimDataModule(n_train=80, n_test=10, seed=1)
    dm2.setup()
    np.testing.assert_array_equal(dm.test_flights[0].positions, dm2.test_flights[0].positions)


def test_datamodule_rejects_bad_settings():
    with pytest.raises(ValueError, match="val_fraction"):
        SimDataModule(val_fraction=1.5)
    with pytest.raises(ValueError, match="windows_per_epoch"):
        SimDataModule(batch_size=64, windows_per_epoch=10)
    with pytest.raises(ValueError, match="missing_rate"):
        SimDataModule(missing_rate=2.0)
    with pytest.raises(ValueError, match="got 40 and 8, of which val_fraction=0.99 takes 40"):
        SimDataModule(n_train=40, n_test=8, val_fraction=0.99).setup("fit")


@pytest.mark.parametrize("kwargs, match", [
    ({"batch_size": True}, "data.batch_size must be an integer, got True"),
    ({"batch_size": 1.5}, "data.batch_size must be an integer"),
    ({"windows_per_epoch": 100.5}, "data.windows_per_epoch must be an integer"),
    ({"seed": "abc"}, "data.seed must be an integer"),
    ({"n_train": "abc"}, "data.n_train and data.n_test must be integers"),
    ({"horizon": "long"}, "data.horizon must be a number"),
    ({"translation": 0.5}, "data.translation must be a list of numbers"),
])
def test_datamodule_settings_of_the_wrong_type_are_named(kwargs, match):
    """These failed deep inside torch or the DataLoader, after the run had started."""
    with pytest.raises(TypeError, match=match):
        SimDataModule(**kwargs)


def _cuts(loader) -> list[list[int]]:
    return [batch["cut"].tolist() for batch in loader]


@pytest.mark.parametrize("world_size", [1, 2, 3])
def test_an_epoch_is_shared_by_processes_and_workers_without_repeats(world_size):
    """Each (process, worker) draws its own batches of the one epoch, reproducibly: together,
    in any split, the batches a single process would draw (a whole number of steps each)."""
    dm = SimDataModule(n_train=20, n_test=2, batch_size=4, windows_per_epoch=28, seed=3)
    dm.setup("fit")

    def windows(epoch, rank=0, world=1):
        return _RandomWindows(dm.train_sampler, dm.n_batches, dm.batch_size, dm.seed,
                              lambda: epoch, rank, world)

    single = _cuts(windows(0))
    assert len(single) == 7 and single == _cuts(windows(0)) != _cuts(windows(1))
    n_steps = 7 // world_size
    for rank in range(world_size):
        ours = windows(0, rank, world_size)
        assert len(ours) == n_steps
        assert _cuts(ours) == single[rank:n_steps * world_size:world_size]
        # two workers: each makes every other batch, the DataLoader interleaves them back
        assert _cuts(DataLoader(ours, batch_size=None, num_workers=2)) == _cuts(ours)


def test_too_short_an_epoch_for_the_processes_is_an_error():
    dm = SimDataModule(n_train=20, n_test=2, batch_size=4, windows_per_epoch=8)
    dm.setup("fit")
    with pytest.raises(ValueError, match="windows_per_epoch must be at least"):
        _RandomWindows(dm.train_sampler, dm.n_batches, dm.batch_size, dm.seed, lambda: 0, 0, 3)


def test_evaluation_windows_are_split_once_in_equal_numbers_of_batches():
    batch = {"cut": torch.arange(7), "values": torch.arange(7.0)[:, None]}
    shares = [list(_EvalBatches(batch, "validation", rank, 3, max_size=2)) for rank in range(3)]
    assert [len(s) for s in shares] == [2, 2, 2]  # ranks hold 3, 2, 2 windows
    scored = sorted(i for s in shares for b in s for i in b["cut"].tolist())
    assert scored == list(range(7))
    assert all(len(b["cut"]) == len(b["values"]) for s in shares for b in s)
    # each window keeps its index among all (the draws it is scored with follow it)
    assert all(b["window"].tolist() == b["cut"].tolist() for s in shares for b in s)
    (whole,) = _EvalBatches(batch, "validation")
    assert whole["cut"].tolist() == list(range(7))
    with pytest.raises(ValueError, match="7 test windows cannot be shared by 8 processes"):
        _EvalBatches(batch, "test", 0, 8)


def test_outlier_augmentation_builds_and_injects_points_in_the_data_range():
    dm = SimDataModule(n_train=20, n_test=2, batch_size=64, windows_per_epoch=64,
                       outlier_rate=0.5, seed=0)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    given = batch["input_mask"]
    moved = given & (batch["inputs"] != batch["values"]).any(-1)
    assert 0.3 < moved.sum() / given.sum() < 0.7  # about half of the given points replaced
    low, high = dm.stats["min"], dm.stats["max"]
    pts = batch["inputs"][moved].numpy()
    assert (pts >= low - 1e-6).all() and (pts <= high + 1e-6).all()
