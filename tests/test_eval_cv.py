"""Honest small-sample evaluation: k-fold cross-validation over recorded flights, intervals on
every headline number, saved results compared with paired ratios, data-size subsets."""

import json
from pathlib import Path

import pytest
from omegaconf import open_dict

from tests.conftest import compose_config
from tvae.config import instantiate
from tvae.eval import compare, cross_validate

# the physics baseline is fitted, not trained: k "trainings" in seconds
CV = ("data=real", "model=physics", "debug=tiny", "logger=none", "eval.folds=3",
      "eval.given=[10,30]", "eval.latency_calls=2", "eval.bootstrap.resamples=500",
      "eval.log_to_mlflow=false")


@pytest.fixture(scope="module")
def cv_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("cv")
    cfg = compose_config(root, list(CV), "cv")
    return {"cfg": cfg, "result": cross_validate(cfg), "out": Path(cfg.paths.output_dir)}


def _all_ids(cfg):
    dm = instantiate(cfg, "data")
    dm.setup("test")
    return dm.ids["train_val"] + dm.ids["test"]


def test_every_flight_is_a_test_flight_exactly_once(cv_run):
    out, result = cv_run["out"], cv_run["result"]
    folds = [json.loads((out / f"fold{i}" / "test_flights.json").read_text())["test"]
             for i in range(3)]
    everyone = _all_ids(cv_run["cfg"])
    assert sorted(sum(folds, [])) == sorted(everyone)  # disjoint and covering
    for i, fold in enumerate(folds):  # each training held out exactly its fold
        saved = json.loads((out / f"fold{i}" / "split.json").read_text())
        assert sorted(saved["test"]) == sorted(fold)
        assert not set(saved["train"]) & set(fold) and not set(saved["val"]) & set(fold)
    assert sorted(result["flights"]["ids"]) == sorted(everyone)
    assert result["n_flights"] == len(everyone) and result["folds"] == 3


def test_every_headline_number_has_an_interval_around_it(cv_run):
    r = cv_run["result"]
    ci = r["ci"]
    assert ci["level"] == 0.9
    for name, value in (("error", r["error_mean"]), ("error_end", r["error_end"]),
                        ("loglik", r["loglik_mean"]), ("energy", r["energy_mean"]),
                        ("axis_1sigma", r["coverage"]["axis_1sigma"])):
        low, high = ci[name]
        assert low < value < high, name
    for e, (low, high) in zip(r["vs_given"]["error"], r["vs_given"]["ci"], strict=True):
        assert low < e < high
    assert 0 < r["energy_mean"] < r["error_mean"]  # the spread term makes it smaller
    assert set(r["crps_mean"]) == {"x", "y", "z"}
    observed = r["calibration"]["observed"]
    assert observed == sorted(observed)  # wider intervals hold more points
    table = (cv_run["out"] / "table.md").read_text()
    assert "| physics | 158 |" in table and "bootstrap interval over flights" in table
    assert (cv_run["out"] / "calibration.png").stat().st_size > 10_000


def test_saved_results_compare_with_paired_ratios(cv_run, tmp_path):
    saved = cv_run["out"] / "results.json"
    cfg = compose_config(tmp_path, [f"+results.a={saved}", f"+results.b={saved}",
                                    "reference=b", "log_to_mlflow=false"], "compare")
    results = compare(cfg)
    assert list(results) == ["a", "b"]
    ratios = (Path(cfg.output_dir) / "ratios.md").read_text()
    assert "| a | 1.00 [1.00, 1.00] | 1.00 [1.00, 1.00] | – | – |" in ratios
    other = json.loads(saved.read_text())
    other["physics"]["flights"]["ids"][0] = "another flight"
    (tmp_path / "other.json").write_text(json.dumps(other))
    with open_dict(cfg):
        cfg.results.a = str(tmp_path / "other.json")
    (Path(cfg.output_dir) / "ratios.md").unlink()
    with pytest.raises(ValueError, match="same test flights; a's and b's differ in 2 flight ids"):
        compare(cfg)  # (from the saved files, before anything is written: it had been after)
    assert not (Path(cfg.output_dir) / "ratios.md").exists()
    with open_dict(cfg):
        cfg.reference = "c"
    with pytest.raises(ValueError, match="reference='c'"):
        compare(cfg)


def test_one_name_one_row(cv_run, tmp_path):
    """A model and saved results of the same name had left one row, the other gone unsaid."""
    saved = cv_run["out"] / "results.json"
    cfg = compose_config(tmp_path, [f"+results.a={saved}", "+models.a=/no/such.ckpt",
                                    "log_to_mlflow=false"], "compare")
    with pytest.raises(ValueError, match=r"\['a'\] named both by the models to score and by "
                                         r"\+results: one table row a name"):
        compare(cfg)


@pytest.mark.parametrize("override, error, match", [
    ("eval.folds=1", ValueError, "eval.folds must be >= 2, got 1"),
    ("eval.folds=2.5", TypeError, "eval.folds must be an integer, got float"),  # had run 2
    ("eval.folds=abc", TypeError, "eval.folds must be an integer, got str"),
    ("eval.given=[10,500]", ValueError, "given=500 must be smaller than the model's horizon"),
])
def test_cross_validation_settings_are_checked_before_the_first_fold(tmp_path, override, error,
                                                                     match):
    """Each had ended in a traceback, the horizon's after a whole fold had trained."""
    from hydra.errors import CompactHydraException

    cfg = compose_config(tmp_path, [*CV, override], "cv")
    with pytest.raises(error, match=match) as caught:
        cross_validate(cfg)
    assert isinstance(caught.value, CompactHydraException)  # (its message, no traceback)
    assert not list(Path(cfg.paths.output_dir).glob("fold*"))


def test_cross_validation_needs_recorded_flights(tmp_path):
    cfg = compose_config(tmp_path, ["model=physics", "debug=tiny", "logger=none"], "cv")
    with pytest.raises(ValueError, match="use data=real"):
        cross_validate(cfg)
    cfg = compose_config(tmp_path, [*CV[:1], "data.split_file=x.json"], "cv")
    with pytest.raises(ValueError, match="split_file"):
        cross_validate(cfg)


def test_train_fraction_keeps_a_nested_subset_and_the_test_set(tmp_path):
    def split(fraction):
        cfg = compose_config(tmp_path, ["data=real", f"data.train_fraction={fraction}"])
        dm = instantiate(cfg, "data")
        dm.setup("fit")
        return dm.ids

    full, quarter, half = split(1.0), split(0.25), split(0.5)
    assert len(quarter["train_val"]) == round(0.25 * len(full["train_val"]))
    assert quarter["test"] == half["test"] == full["test"]
    assert set(quarter["train_val"]) < set(half["train_val"]) < set(full["train_val"])
    with pytest.raises(ValueError, match="train_fraction"):
        split(0.0)
