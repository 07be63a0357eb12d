"""Evaluation metrics on predictions with known answers, and the eval / compare entry points."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import DictConfig, OmegaConf, open_dict

from tests.conftest import TINY
from tvae import metrics as ev
from tvae.eval import compare, evaluate, evaluate_predictor
from tvae.forecast import Forecast
from tvae.forecaster import ForecasterConfig
from tvae.predictor import Predictor
from tvae.streams import trajectory_seeds


def _forecast(mean, cov, noise=1e-12):
    """A Forecast whose samples have exactly this mean (K, D) and covariance (K, D, D): 2D
    samples mean ± c·L e_d (L the Cholesky factor), c² = (2D - 1) / 2 for the S - 1 divisor."""
    k, d = mean.shape
    c = np.sqrt((2 * d - 1) / 2)
    u = np.concatenate([np.eye(d), -np.eye(d)]) * c  # (2D, D)
    samples = mean + np.einsum("kde,se->skd", np.linalg.cholesky(cov), u)
    return Forecast(np.arange(k) * 0.01, samples, np.full(d, noise))


def test_forecast_helper_has_the_asked_moments():
    rng = np.random.default_rng(3)
    mean, a = rng.normal(size=(4, 3)), rng.normal(size=(4, 3, 3))
    cov = a @ np.swapaxes(a, 1, 2) + np.eye(3) * 0.1
    f = _forecast(mean, cov, noise=0.5)
    np.testing.assert_allclose(f.mean, mean, atol=1e-12)
    np.testing.assert_allclose(f.cov, cov, atol=1e-12)
    np.testing.assert_allclose(f.measurement_cov, cov + 0.5 * np.eye(3), atol=1e-12)


def test_perfect_prediction_has_zero_error():
    truth = np.random.default_rng(0).normal(size=(20, 3))
    s = ev.score_forecast(_forecast(truth, np.tile(np.eye(3) * 1e-4, (20, 1, 1))), truth,
                          last_given=-0.01, dt=0.01)
    np.testing.assert_allclose(s.error, 0.0, atol=1e-12)
    np.testing.assert_array_equal(s.step, np.arange(1, 21))


def test_steps_ahead_count_grid_steps_not_observations():
    """Dropped frames (every other one here) or a camera faster than the grid: the horizon
    curve's step is the time ahead in grid steps, not the observation's index."""
    f = _forecast(np.zeros((5, 3)), np.tile(np.eye(3), (5, 1, 1)))  # times 0, 0.01, ... 0.04
    np.testing.assert_array_equal(ev.score_forecast(f, np.zeros((5, 3)), -0.01, 0.005).step,
                                  [2, 4, 6, 8, 10])
    np.testing.assert_array_equal(ev.score_forecast(f, np.zeros((5, 3)), 0.0, 0.02).step,
                                  [1, 1, 1, 2, 2])  # a time on the given's step: the next


def test_shifted_mean_gives_the_expected_error_and_likelihood():
    truth = np.zeros((5, 3))
    mean = np.tile([0.03, 0.04, 0.0], (5, 1))
    cov = np.tile(np.diag([0.01, 0.02, 0.03]) ** 2, (5, 1, 1))
    s = ev.score_forecast(_forecast(mean, cov), truth, last_given=-0.01, dt=0.01)
    np.testing.assert_allclose(s.error, 0.05)
    var = np.array([0.01, 0.02, 0.03]) ** 2
    expected = -0.5 * (np.sum(np.array([0.03, 0.04, 0]) ** 2 / var)
                       + np.log(var).sum() + 3 * np.log(2 * np.pi))
    np.testing.assert_allclose(s.loglik, expected)
    np.testing.assert_allclose(s.mahalanobis2, 9 + 4)


def test_samples_from_the_true_gaussian_are_calibrated():
    rng = np.random.default_rng(1)
    k = 20000
    a = rng.normal(size=(3, 3))
    cov = a @ a.T + np.eye(3) * 0.1
    truth = rng.multivariate_normal(np.zeros(3), cov, size=k)
    s = ev.score_forecast(_forecast(np.zeros((k, 3)), np.tile(cov, (k, 1, 1))), truth,
                          -0.01, 0.01)
    got = ev.coverage(s)
    for name, nominal in ev.NOMINAL.items():
        assert got[name] == pytest.approx(nominal, abs=0.015), name
    # an over-confident model (cov / 4) covers far less
    s = ev.score_forecast(_forecast(np.zeros((k, 3)), np.tile(cov / 4, (k, 1, 1))), truth,
                          -0.01, 0.01)
    assert ev.coverage(s)["axis_1sigma"] < 0.45


class LineForecaster(torch.nn.Module):
    """Extrapolates the line through the first and last given grid steps: exact on lines."""

    def __init__(self, n_steps: int, dim: int, dt: float) -> None:
        super().__init__()
        self.config = ForecasterConfig(n_steps, dim, dt, (0.0,) * dim, (1.0,) * dim)

    def sample(self, values, mask, n_samples, generator=None, n_steps=None):
        out = []
        for v, m in zip(values, mask, strict=True):
            idx = torch.nonzero(m)[:, 0]
            i, j = int(idx[0]), int(idx[-1])
            slope = (v[j] - v[i]) / (j - i)
            out.append(v[i] + slope * (torch.arange(len(m))[:, None] - i))
        return torch.stack(out)[None, :, :n_steps].repeat(n_samples, 1, 1, 1)

    @property
    def noise_var(self):
        return torch.full((3,), 1e-6)


def _line_predictor() -> Predictor:
    return Predictor(LineForecaster(n_steps=50, dim=3, dt=0.01), "line")


def _line_flights(n=6, steps=50, dt=0.01):
    rng = np.random.default_rng(0)
    t = np.arange(steps) * dt
    return [(5.0 + t, rng.normal(size=3) + rng.normal(size=3) * t[:, None]) for _ in range(n)]


def test_forecast_flights_and_curves_on_an_exact_model():
    p = _line_predictor()
    s = ev.forecast_flights(p, _line_flights(), n_given=10, n_samples=4)
    assert len(s.error) == 6 * 40
    np.testing.assert_allclose(s.error, 0.0, atol=1e-5)
    curve = ev.by_step(s, 40)
    assert curve["count"].tolist() == [6] * 40
    with pytest.raises(ValueError, match="no flight has more than"):
        ev.forecast_flights(p, _line_flights(), n_given=50, n_samples=4)


def test_every_flight_gets_its_own_draws_whatever_the_batch(predictor):
    """One seed per batch had given every flight of it the same latent draws: their
    Monte-Carlo errors moved together, and a bootstrap over flights left that spread out."""
    from datamodules.simulator import BallSimulator

    sim = BallSimulator().simulate(5, seed=3)
    flights = [(f.times, f.positions) for f in sim] + [(sim[0].times, sim[0].positions)]

    def forecasts(batch_size):
        return {i: f.samples for i, f, _, _ in ev.forecast_usable(
            predictor, ev.usable_flights(flights, predictor.horizon, 20), 20, 8, seed=4,
            batch_size=batch_size)}

    together, apart = forecasts(64), forecasts(2)
    for i in together:  # the same forecast of a flight whatever batch it was in
        np.testing.assert_allclose(together[i], apart[i], rtol=1e-5, atol=1e-5)
    # the same flight twice: its own draws each time (its index), not the batch's
    assert not np.allclose(together[0], together[5], atol=1e-3)
    assert trajectory_seeds(4, [0, 5]) != trajectory_seeds(5, [0, 5])


def test_trajectory_seeds_never_coincide_across_seeds_indices_or_streams():
    """Seed and index had been one SeedSequence entropy list: a seed of 2**32 or more split
    into words, so (2**32, flight 0) drew what (0, flight 1) drew; and a calibration fitted on
    validation flight i had used the very draws that scored test flight i."""
    from tvae.streams import STREAMS

    assert trajectory_seeds(2**32, [0]) != trajectory_seeds(0, [1])
    assert trajectory_seeds(2**64 - 1, [0]) != trajectory_seeds(2**32 - 1, [2**32 - 1])
    drawn = {s for stream in STREAMS for seed in (0, 1, 2**32, 2**64 - 1)
             for s in trajectory_seeds(seed, range(50), stream)}
    assert len(drawn) == len(STREAMS) * 4 * 50
    assert trajectory_seeds(7, [3, 9]) == trajectory_seeds(7, [3, 9], "evaluation")
    with pytest.raises(ValueError, match=r"stream must be one of .*got 'eval'"):
        trajectory_seeds(0, [0], "eval")


@pytest.mark.parametrize("camera", ["dropped frames", "faster than the grid"])
def test_the_horizon_end_and_the_curve_are_counted_in_time(make_cfg, camera):
    """The n given observations need not fill the first n grid steps: with frames dropped
    among them the horizon end had been NaN (its steps ahead taken as n_steps - n_given, which
    no point reached), with a faster camera another window per flight, and the curve had cut
    the points beyond n_steps - n_given steps ahead."""
    p = _line_predictor()  # 50 grid steps of 0.01 s
    cfg = make_cfg("ckpt=x", "n_given=10", "given=[10]", "latency_calls=1",
                   "bootstrap.resamples=100", config_name="eval")
    if camera == "dropped frames":  # the 10 given span steps 0..19; the future 20..49
        times = np.delete(np.arange(50) * 0.01, range(3, 13))
    else:  # 250 Hz: the last 10 grid steps (40..49) hold 24 frames (0.396 .. 0.488 s)
        times = np.arange(123) * 0.004
    flights = [(5.0 + times, x[:len(times)]) for _, x in _line_flights(3, steps=123)]
    r = evaluate_predictor(p, flights, cfg)
    assert r["flights"]["totals"]["error_end"]["count"] == [10 if camera == "dropped frames"
                                                            else 24] * 3
    assert np.isfinite(r["error_end"])
    assert sum(r["horizon"]["count"]) == sum(r["flights"]["totals"]["error"]["count"])


def test_results_json_is_strict_json_and_reads_back(make_cfg, tmp_path):
    """NaN (an interval of one flight) had been written as a bare NaN, which is no JSON."""
    from tvae.eval import _saved_result
    from tvae.report import write_outputs

    cfg = make_cfg("ckpt=x", "given=[10]", "latency_calls=1", "bootstrap.resamples=100",
                   config_name="eval")
    result = evaluate_predictor(_line_predictor(), _line_flights(1), cfg)
    assert np.isnan(result["ci"]["error"]).all()  # one flight: no interval
    write_outputs({"line": result}, tmp_path)
    text = (tmp_path / "results.json").read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in results.json"))
    back = _saved_result(str(tmp_path / "results.json"), "line")
    assert np.isnan(back["ci"]["error"]).all() and back["error_mean"] == result["error_mean"]


def test_a_forecast_without_spread_or_noise_has_no_likelihood_and_says_so():
    """numpy's 'Matrix is not positive definite' had named neither the forecast nor why."""
    flat = Forecast(np.arange(3) * 0.01, np.zeros((4, 3, 3)), np.zeros(3))
    with pytest.raises(ValueError, match="not positive definite .* no likelihood"):
        ev.score_forecast(flat, np.zeros((3, 3)), -0.01, 0.01)


def test_evaluate_predictor_checks_the_data(make_cfg):
    cfg = make_cfg("ckpt=x", config_name="eval")
    p = _line_predictor()
    flights2d = [(t, x[:, :2]) for t, x in _line_flights()]
    with pytest.raises(ValueError, match="D = 2"):
        evaluate_predictor(p, flights2d, cfg)
    with open_dict(cfg):
        cfg.n_given = 60
    with pytest.raises(ValueError, match="n_given=60"):
        evaluate_predictor(p, _line_flights(), cfg)


@pytest.mark.parametrize("override, match", [
    ("given=[-5,10]", "every entry of given must be >= 1, got -5"),
    ("n_given=0", "n_given must be >= 1, got 0"),
    ("latency_calls=0", "latency_calls must be >= 1"),
    ("bootstrap.resamples=0", "bootstrap.resamples must be >= 100"),
    # 5 resamples gave intervals that did not hold the estimate
    ("bootstrap.resamples=5", "bootstrap.resamples must be >= 100, got 5"),
    ("bootstrap.level=1.5", r"bootstrap.level must be a number in \(0, 1\)"),
    ("n_samples=1", "n_samples must be >= 2"),
])
def test_bad_scoring_settings_are_refused_before_any_model_runs(make_cfg, tmp_path, override,
                                                                 match):
    """A negative n would slice (all but the last 5 observations given) and score silently;
    the others would fail deep inside scoring, after the data is loaded."""
    cfg = make_cfg("ckpt=/no/such/model.ckpt", *_eval_overrides(tmp_path), override,
                   config_name="eval")
    with pytest.raises(ValueError, match=match):
        evaluate(cfg)  # (before the checkpoint is looked for)


def test_looking_up_a_run_in_a_store_that_is_not_there_creates_none(make_cfg, tmp_path):
    """MLflow makes a store on first contact: a misspelt tracking_uri had been left a new,
    empty store by a look-up that found nothing."""
    from tvae.eval import compare

    store = tmp_path / "nope" / "mlflow.db"
    cfg = make_cfg("run_id=abc", f"tracking_uri=sqlite:///{store}", "log_to_mlflow=false",
                   config_name="eval")
    with pytest.raises(ValueError, match=rf"'abc' is neither a checkpoint file nor an MLflow "
                                         rf"run id: there is no MLflow store at {store}"):
        evaluate(cfg)
    cfg = make_cfg("experiment_tag=paper", f"tracking_uri=sqlite:///{store}",
                   "log_to_mlflow=false", config_name="compare")
    with pytest.raises(ValueError, match=rf"experiment_tag=paper: there is no MLflow store at "
                                         rf"{store}"):
        compare(cfg)
    assert not (tmp_path / "nope").exists()


def test_bootstrap_must_be_a_mapping(make_cfg, tmp_path):
    """bootstrap=5 had ended in "'int' object has no attribute 'resamples'"."""
    cfg = make_cfg("ckpt=/no/such/model.ckpt", *_eval_overrides(tmp_path), "bootstrap=5",
                   config_name="eval")
    with pytest.raises(TypeError, match="bootstrap must be a mapping of resamples and level"):
        evaluate(cfg)


@pytest.mark.parametrize("override, match", [
    ("n_given=300", "n_given=300 must be smaller than the model's horizon of"),
    ("given=[10,300]", "given=300 must be smaller than the model's horizon of"),
    ("output_dir=/proc/no/such", "output_dir=/proc/no/such cannot be made"),
])
def test_what_the_model_and_folder_allow_is_checked_before_scoring(tiny_run, make_cfg, tmp_path,
                                                                   override, match):
    """Each had been found while scoring (after the data was read, or everything scored),
    with a traceback."""
    from hydra.errors import CompactHydraException

    cfg = make_cfg(f"ckpt={tiny_run['ckpt']}", *_eval_overrides(tmp_path), override,
                   "log_to_mlflow=false", config_name="eval")
    with pytest.raises(ValueError, match=match) as caught:
        evaluate(cfg)
    assert isinstance(caught.value, CompactHydraException)
    assert not list(tmp_path.rglob("results.json"))


def test_scoring_needs_a_seed(make_cfg, tmp_path):
    """seed=null had passed the check and failed inside scoring ("unsupported operand")."""
    cfg = make_cfg("ckpt=/no/such/model.ckpt", *_eval_overrides(tmp_path), "seed=null",
                   config_name="eval")
    with pytest.raises(TypeError, match="seed must be an integer, got NoneType"):
        evaluate(cfg)  # (before the checkpoint is looked for)
    cfg = make_cfg("ckpt=/no/such/model.ckpt", *_eval_overrides(tmp_path), "seed=-1",
                   config_name="eval")
    with pytest.raises(ValueError, match=r"seed must be in \[0, 18446744073709551615\]"):
        evaluate(cfg)


@pytest.mark.parametrize("override", ["given=10", "given=[]"])
def test_the_curves_given_must_be_a_list(make_cfg, tmp_path, override):
    """given=10 had ended in "'int' object is not iterable" from inside scoring."""
    cfg = make_cfg("ckpt=/no/such/model.ckpt", *_eval_overrides(tmp_path), override,
                   config_name="eval")
    with pytest.raises(TypeError, match="given must be a non-empty list of integers >= 1"):
        evaluate(cfg)


def test_the_curve_runs_in_order_whatever_the_order_given(make_cfg):
    """given=[30,10,20] had kept that order in the CSV and drawn a scrambled interval band."""
    cfg = make_cfg("ckpt=x", "given=[30,10,20,10]", "latency_calls=1",
                   "bootstrap.resamples=100", config_name="eval")
    assert evaluate_predictor(_line_predictor(), _line_flights(), cfg)["vs_given"]["n"] == \
        [10, 20, 30]


def test_bad_compare_settings_are_refused_before_any_model_runs(make_cfg, tmp_path):
    base = ["+models.a=/no/such/a.ckpt", *_eval_overrides(tmp_path)]
    with pytest.raises(ValueError, match=r"reference='b' names none of the models.*\['a'\]"):
        compare(make_cfg(*base, "reference=b", config_name="compare"))
    with pytest.raises(ValueError, match=r"robustness takes \[dropped fraction, outlier "
                                         r"fraction\] pairs in \[0, 1\).*got 0.5"):
        compare(make_cfg(*base, "robustness=[0.5]", config_name="compare"))
    with pytest.raises(ValueError, match="robustness takes"):
        compare(make_cfg(*base, "robustness=[[0,2]]", config_name="compare"))
    with pytest.raises(ValueError, match=r"robustness takes.*got \[1, 0\]"):  # all dropped
        compare(make_cfg(*base, "robustness=[[1,0]]", config_name="compare"))


@pytest.mark.parametrize("text", ["{not json", '{"a": {"kind": "tvae"}}', "[1, 2]",
                                  "without latency_ms"])
def test_a_saved_result_that_is_not_one_is_named(make_cfg, tmp_path, text):
    """A malformed results file had ended in json's or a KeyError's traceback."""
    bad = tmp_path / "results.json"
    if text == "without latency_ms":  # a whole result but for one key the table reads
        from tvae.eval import RESULT_KEYS

        text = json.dumps({"a": {k: {} for k in RESULT_KEYS if k != "latency_ms"}})
    bad.write_text(text)
    cfg = make_cfg(f"+results.a={bad}", *_eval_overrides(tmp_path), config_name="compare")
    with pytest.raises(ValueError, match=rf"results\.a={re.escape(str(bad))} is not a "
                                         r"results\.json of tvae-eval or tvae-cv"):
        compare(cfg)


def test_saved_results_on_other_simulated_flights_are_not_paired(tiny_run, make_cfg, tmp_path):
    """Simulated flights had the ids 0..n-1 whatever the data's seed: results on two other
    test sets passed the pairing check, and the ratio table paired unrelated flights."""
    saved = {}
    for seed in (0, 7):
        cfg = make_cfg(f"ckpt={tiny_run['ckpt']}", *_eval_overrides(tmp_path), f"data.seed={seed}",
                       "log_to_mlflow=false", config_name="eval")
        with open_dict(cfg):
            cfg.output_dir = str(tmp_path / f"seed{seed}")
        evaluate(cfg)
        saved[seed] = tmp_path / f"seed{seed}" / "results.json"

    def paired(a: Path, b: Path) -> DictConfig:
        return make_cfg(f"+results.a={a}", f"+results.b={b}", "reference=b",
                        "log_to_mlflow=false", config_name="compare")

    compare(paired(saved[0], saved[0]))
    with pytest.raises(ValueError, match="same test flights; a's and b's differ in 12 flight ids$"):
        compare(paired(saved[7], saved[0]))
    old = json.loads(saved[0].read_text())  # as written before flights had content ids
    old["tvae"]["flights"]["ids"] = [str(i) for i in range(6)]
    (tmp_path / "old.json").write_text(json.dumps(old))
    with pytest.raises(ValueError, match="names its simulated flights by index only"):
        compare(paired(tmp_path / "old.json", saved[0]))


def test_results_given_different_numbers_of_observations_are_not_compared(make_cfg, tmp_path):
    """One table labels every row with the first result's n_given: a model given 150
    observations had stood beside one given 30 as if they had answered the same question."""
    from tvae.eval import RESULT_KEYS

    paths = []
    for name, n in (("a", 30), ("b", 150)):
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps({name: {**{k: {} for k in RESULT_KEYS}, "n_given": n}}))
    cfg = make_cfg(*(f"+results.{p.stem}={p}" for p in paths), *_eval_overrides(tmp_path),
                   config_name="compare")
    with pytest.raises(ValueError, match=r"different numbers of observations \(n_given "
                                         r"\{'a': 30, 'b': 150\}\)"):
        compare(cfg)


def test_a_model_is_not_scored_on_data_of_another_grid(tiny_run, make_cfg, tmp_path):
    """Flights at another rate (or of another horizon) put every observation at the wrong
    grid step: scored silently, the numbers were those of another problem."""
    for override in ("data.rate_hz=100", "data.horizon=0.9"):
        for cfg in (make_cfg(f"ckpt={tiny_run['ckpt']}", *_eval_overrides(tmp_path), override,
                             config_name="eval"),
                    make_cfg(f"+models.a={tiny_run['ckpt']}", f"+models.b={tiny_run['ckpt']}",
                             *_eval_overrides(tmp_path), override, config_name="compare")):
            with pytest.raises(ValueError, match=r"the data \(\d+ steps of .* s, D = 3\) is "
                                                 r"not the model's \(\d+ steps of"):
                (evaluate if cfg.get("ckpt") else compare)(cfg)


def test_compare_checks_every_model_before_scoring_any(tiny_run, make_cfg, tmp_path,
                                                       monkeypatch):
    """A bad last model had been found only after the others' scoring (minutes each)."""
    import tvae.eval

    scored = []
    monkeypatch.setattr(tvae.eval, "evaluate_predictor", lambda *a, **k: scored.append(a))
    missing = tmp_path / "no_such.ckpt"
    cfg = make_cfg(f"+models.a={tiny_run['ckpt']}", f"+models.b={missing}",
                   *_eval_overrides(tmp_path), config_name="compare")
    with pytest.raises((FileNotFoundError, ValueError), match=re.escape(str(missing))):
        compare(cfg)
    assert scored == []


def test_a_fault_while_scoring_keeps_its_traceback(tiny_run, make_cfg, tmp_path,
                                                   monkeypatch):
    """Only the input checks print as their message alone: the whole command had been
    wrapped, so a genuine bug in scoring lost its traceback and exception kind."""
    from hydra.errors import CompactHydraException

    import tvae.eval

    def bug(*args, **kwargs):
        raise TypeError("a bug in scoring")

    monkeypatch.setattr(tvae.eval, "evaluate_predictor", bug)
    cfg = make_cfg(f"ckpt={tiny_run['ckpt']}", *_eval_overrides(tmp_path), config_name="eval")
    with pytest.raises(TypeError, match="a bug in scoring") as caught:
        evaluate(cfg)
    assert not isinstance(caught.value, CompactHydraException)
    cfg = make_cfg("ckpt=no_such.ckpt", *_eval_overrides(tmp_path), config_name="eval")
    with pytest.raises(CompactHydraException, match="no_such.ckpt"):  # an input: compact
        evaluate(cfg)


def test_given_past_the_models_horizon_is_an_error():
    p = _line_predictor()
    cfg = OmegaConf.create({"n_given": 5, "given": [5, p.n_steps], "n_samples": 4, "seed": 0,
                            "latency_calls": 1})
    with pytest.raises(ValueError, match=f"given={p.n_steps} must be smaller than the model's "
                                         f"horizon"):
        evaluate_predictor(p, _line_flights(), cfg)


def _eval_overrides(tmp_path):
    return ["data.n_train=20", "data.n_test=6", "given=[5,10,30]", "latency_calls=5",
            f"tracking_uri=sqlite:///{tmp_path}/mlruns/mlflow.db"]


def test_eval_end_to_end_logs_to_the_models_run(tiny_run, make_cfg, tmp_path):
    import mlflow

    uri = f"sqlite:///{tiny_run['root']}/mlruns/mlflow.db"
    cfg = make_cfg(f"ckpt={tiny_run['ckpt']}", *_eval_overrides(tmp_path)[:-1],
                   f"tracking_uri={uri}", config_name="eval")
    result = evaluate(cfg)
    out = Path(cfg.output_dir)
    for name in ("results.json", "table.md", "error_vs_horizon.png", "error_vs_given.png",
                 "tvae_error_vs_horizon.csv", "tvae_error_vs_given.csv"):
        assert (out / name).is_file(), name
    assert json.loads((out / "results.json").read_text())["tvae"]["vs_given"]["n"] == [5, 10, 30]
    assert result["error_mean"] > 0 and 0 <= result["coverage"]["axis_1sigma"] <= 1
    client = mlflow.MlflowClient(uri)
    run = client.search_runs([client.get_experiment_by_name("train").experiment_id])[0]
    metrics = client.get_run(run.info.run_id).data.metrics
    assert metrics["eval/error_given30"] == pytest.approx(result["vs_given"]["error"][2])


def test_a_calibrated_copy_is_scored_in_a_run_of_its_own(tiny_run, make_cfg, tmp_path):
    """A tvae-calibrate output carries its training run's id: its scores had gone into that
    run, after (and in the UI instead of) those of the run's own model."""
    import mlflow

    from tvae.calibration import calibrate

    uri = f"sqlite:///{tiny_run['root']}/mlruns/mlflow.db"
    copy = tmp_path / "calibrated.ckpt"
    calibrate(make_cfg(f"ckpt={tiny_run['ckpt']}", f"out={copy}", "temperature=1.0",
                       "data.n_train=40", "data.n_test=8", "calibration.repeats=1",
                       config_name="calibrate"))
    client = mlflow.MlflowClient(uri)
    (train_run,) = client.search_runs([client.get_experiment_by_name("train").experiment_id])
    before = client.get_metric_history(train_run.info.run_id, "eval/error_mean")
    cfg = make_cfg(f"ckpt={copy}", *_eval_overrides(tmp_path)[:-1], f"tracking_uri={uri}",
                   "task_name=eval_derived", config_name="eval")
    result = evaluate(cfg)
    assert client.get_metric_history(train_run.info.run_id, "eval/error_mean") == before
    (run,) = client.search_runs([client.get_experiment_by_name("eval_derived").experiment_id])
    assert run.data.metrics["eval/error_mean"] == pytest.approx(result["error_mean"])
    assert run.data.tags["model_run_id"] == train_run.info.run_id
    assert run.data.tags["derived_by"] == "tvae-calibrate"
    assert run.data.tags["derived_from"] == str(Path(tiny_run["ckpt"]).resolve())


def test_a_checkpoint_whose_run_is_in_another_store_logs_to_a_new_run(tiny_run, make_cfg,
                                                                        tmp_path, caplog):
    """A checkpoint copied away from its store had been scored, then failed on MLflow's
    'Run not found' while logging (exit status 1, nothing logged)."""
    import mlflow

    uri = f"sqlite:///{tmp_path}/elsewhere.db"
    cfg = make_cfg(f"ckpt={tiny_run['ckpt']}", *_eval_overrides(tmp_path)[:-1],
                   f"tracking_uri={uri}", config_name="eval")
    with caplog.at_level("WARNING", logger="tvae.eval"):
        result = evaluate(cfg)
    assert "is not in" in caplog.text and "the results go to a new run" in caplog.text
    client = mlflow.MlflowClient(uri)
    (run,) = client.search_runs([client.get_experiment_by_name("eval").experiment_id])
    assert run.data.metrics["eval/error_mean"] == pytest.approx(result["error_mean"])


def test_results_of_a_deleted_run_go_to_a_new_run(tmp_path, caplog, monkeypatch):
    """A run in MLflow's trash passed the lookup, then refused the logging. The new run's
    experiment keeps its files with the store's (MLflow's default had been a folder relative
    to the working directory)."""
    import mlflow

    from tvae.eval import _log_to_mlflow

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = mlflow.MlflowClient(uri)
    deleted = client.create_run(client.create_experiment("train")).info.run_id
    client.delete_run(deleted)
    table = tmp_path / "table.md"
    table.write_text("| a |\n")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    with caplog.at_level("WARNING", logger="tvae.eval"):
        _log_to_mlflow(uri, "eval", deleted, {"eval/error_mean": 0.5}, [table], "eval-tvae",
                       str(tmp_path / "root"))  # (a sqlite store's files go beside it)
    assert f"{deleted} is not in" in caplog.text
    (run,) = client.search_runs([client.get_experiment_by_name("eval").experiment_id])
    assert run.data.metrics == {"eval/error_mean": 0.5}
    assert list((tmp_path / "artifacts").rglob("table.md")) and not list(elsewhere.rglob("*"))


def test_compare_two_runs_makes_one_table_and_shared_figures(tiny_run, make_cfg, tmp_path):
    from tvae.train import train

    physics_cfg = make_cfg("model=physics", *TINY, "logger=none", "test=false")
    train(physics_cfg)
    physics_ckpt = Path(physics_cfg.paths.output_dir) / "checkpoints/best.ckpt"
    cfg = make_cfg(f"+models.tvae={tiny_run['ckpt']}", f"+models.physics={physics_ckpt}",
                   *_eval_overrides(tmp_path), "robustness=[[0,0],[0.95,0]]",
                   config_name="compare")
    with open_dict(cfg):
        cfg.output_dir = str(tmp_path / "cmp")
    results = compare(cfg)
    assert list(results) == ["tvae", "physics"]
    table = (tmp_path / "cmp" / "table.md").read_text()
    assert "| tvae |" in table and "| physics |" in table
    assert (tmp_path / "cmp" / "error_vs_horizon.png").stat().st_size > 10_000
    # the ball model cannot predict from the 1-2 observations left of 30 at 95 % dropped: a
    # dash and the reason (it had ended the comparison in its traceback), the TVAE's number
    rows = (tmp_path / "cmp" / "robustness.md").read_text().splitlines()
    assert re.fullmatch(r"\| 0% \| 0% \| \d\.\d{3} \| \d\.\d{3} \|", rows[2])
    assert re.fullmatch(r"\| 95% \| 0% \| \d\.\d{3} \| – \|", rows[3])
    assert any(r.startswith("–: physics at 95% dropped, 0% outliers: the physics model needs "
                            "at least 3 observations") for r in rows)


def test_only_too_few_observations_become_a_dash_in_the_robustness_table(tiny_run, make_cfg,
                                                                         monkeypatch):
    """Any ValueError of a model had become a dash with its message: a fault of the model
    or the data passed for a query's limit."""
    from tvae.eval import robustness_table

    def fail(*args, **kwargs):
        raise ValueError("a fault, not a query's limit")

    cfg = make_cfg(config_name="compare")
    monkeypatch.setattr(ev, "forecast_flights", fail)
    with pytest.raises(ValueError, match="a fault, not a query's limit"):
        robustness_table({"tvae": tiny_run["ckpt"]}, [], [(0.5, 0.0)], cfg)


def test_unknown_model_references_are_clear_errors(make_cfg, tmp_path):
    cfg = make_cfg("run_id=0123456789abcdef", *_eval_overrides(tmp_path), config_name="eval")
    with pytest.raises(ValueError, match="neither a checkpoint file nor an MLflow run id"):
        evaluate(cfg)
    cfg = make_cfg(*_eval_overrides(tmp_path), config_name="eval")
    with pytest.raises(ValueError, match="exactly one model"):
        evaluate(cfg)
    cfg = make_cfg("experiment_tag=nothing-here", *_eval_overrides(tmp_path),
                   config_name="compare")
    import mlflow

    mlflow.MlflowClient(cfg.tracking_uri).search_experiments()  # a store, with no such run
    with pytest.raises(ValueError, match="no finished run tagged"):
        compare(cfg)


def test_corrupting_the_given_observations():
    p = _line_predictor()
    dropped = ev.forecast_flights(p, _line_flights(), 10, 4, missing_rate=0.3)
    np.testing.assert_allclose(dropped.error, 0.0, atol=1e-5)  # a line survives missing points
    noisy = ev.forecast_flights(p, _line_flights(), 10, 4, outlier_rate=0.5)
    assert noisy.error.mean() > 0.1  # outliers do not
    assert len(noisy.error) == len(dropped.error)  # the scored future is never corrupted
    with pytest.raises(ValueError, match="missing_rate"):
        ev.forecast_flights(p, _line_flights(), 10, 4, missing_rate=1.0)


def test_repeated_time_stamps_go_to_the_predictor_which_averages_them():
    p = _line_predictor()
    times, pos = _line_flights(1)[0]
    times = np.insert(times, 5, times[5])  # a recorder repeated a time stamp
    pos = np.insert(pos, 5, pos[5], axis=0)
    s = ev.forecast_flights(p, [(times, pos)], n_given=10, n_samples=4)
    assert len(s.error) == 41  # 10 given rows (one repeated), the 41 others scored
    np.testing.assert_allclose(s.error, 0.0, atol=1e-5)
    assert ev.usable_lengths([(times, pos)], 0.49) == [51]
    assert not hasattr(ev, "merge_repeats")
