"""`tvae-eval`, `tvae-compare`, `tvae-cv`: the paper's evaluation for any model, through its
predictor, with bootstrap intervals over flights and proper scores of the samples.

    tvae-eval ckpt=outputs/train/<run>/checkpoints/best.ckpt      # or run_id=<MLflow run id>
    tvae-compare +models.tvae=<run id> +models.lstm=<ckpt> ...    # or experiment_tag=paper_sim
    tvae-compare +results.a=<results.json> +results.b=... reference=b  # saved results, ratios
    tvae-cv experiment=real_mpi model=tvae eval.folds=5           # k trainings, every flight
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import hydra
import numpy as np
from omegaconf import DictConfig, OmegaConf, open_dict

from tvae import metrics, scoring
from tvae.checkpoint import DERIVED, read_checkpoint
from tvae.config import (
    CONFIG_DIR,
    ConfigValueError,
    artifact_location,
    input_errors,
    instantiate,
    silence_benign_warnings,
)
from tvae.forecaster import DataSpec, TooFewObservationsError, flight_arrays
from tvae.heldout import SeenFlightsError, check_unseen, run_split
from tvae.locks import missing_store
from tvae.predictor import Predictor, load_predictor
from tvae.query import MAX_SEED, check_count, check_counts
from tvae.report import (
    END_STEPS,
    check_same_flights,
    json_numbers,
    markdown_table,
    ratio_table,
    write_outputs,
)
from tvae.runs import run_exists

log = logging.getLogger(__name__)


def resolve_model(ref: str, tracking_uri: str) -> tuple[str, str | None]:
    """A checkpoint path, or an MLflow run id → (checkpoint path, run id or None)."""
    path = Path(str(ref))
    if path.is_file():
        return str(path), read_checkpoint(path).get("mlflow_run_id")
    if missing := missing_store(tracking_uri):
        raise ValueError(f"{ref!r} is neither a checkpoint file nor an MLflow run id: there is "
                         f"no MLflow store at {missing} (tracking_uri)")
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=tracking_uri)
    try:
        run = client.get_run(str(ref))
    except Exception:
        raise ValueError(f"{ref!r} is neither a checkpoint file nor an MLflow run id in "
                         f"{tracking_uri}") from None
    best = run.data.tags.get("best_checkpoint")
    # the tagged path is taken where the file there is still this run's: a run folder used
    # again holds another run's best.ckpt at that path (this one's was set aside)
    if best and Path(best).is_file() and \
            read_checkpoint(best).get("mlflow_run_id") in (None, run.info.run_id):
        return best, run.info.run_id
    try:
        local = client.download_artifacts(run.info.run_id, "checkpoints/best.ckpt")
    except Exception:
        raise ValueError(f"MLflow run {ref} has no best checkpoint (tag or artifact)") from None
    return local, run.info.run_id


# fewer resamples give intervals that need not even hold the estimate (BCa corrects from them)
MIN_RESAMPLES = 100
HEADLINE = ("error", "error_end", "loglik", "energy", "axis_1sigma", "axis_2sigma",
            "ball_1sigma", "ball_2sigma")


@dataclass
class FlightEvaluation:
    """A model's forecasts of test flights, scored per flight: given n_given observations
    (`main`) and for the error-vs-given curve. Evaluations of disjoint flight sets (the folds
    of a cross-validation) concatenate into one."""

    ids: list[str]
    main: scoring.FlightScores
    vs_given: dict[int, scoring.FlightScores]
    latency_ms: dict[str, float]

    @staticmethod
    def concat(parts: list[FlightEvaluation]) -> FlightEvaluation:
        def join(scores: list[scoring.FlightScores]) -> scoring.FlightScores:
            return scoring.FlightScores(scores[0].n_given, *(
                sum((getattr(x, f) for x in scores), []) for f in scoring.FlightScores.PER_FLIGHT))

        def curve_point(part: FlightEvaluation, n: int) -> scoring.FlightScores:
            # a fold whose flights are all too short for n scores none of them
            return part.vs_given.get(n) or scoring.FlightScores.empty(n, len(part.ids))

        ns = sorted(set().union(*(p.vs_given for p in parts)))
        return FlightEvaluation(
            sum((p.ids for p in parts), []), join([p.main for p in parts]),
            {n: join([curve_point(p, n) for p in parts]) for n in ns},
            {k: float(np.median([p.latency_ms[k] for p in parts])) for k in parts[0].latency_ms})


def curve_given(cfg: DictConfig, n_steps: int) -> tuple[int, list[int]]:
    """cfg.n_given and the numbers of given observations of the error-vs-given curve
    (cfg.given, default 5, 10, 15, ...), each checked against the model's horizon."""
    n_given = int(cfg.n_given)
    given = check_counts("given", cfg.given) if cfg.get("given") is not None else \
        list(range(5, n_steps, 5))
    for name, n in [("n_given", n_given), *(("given", n) for n in given)]:
        if n >= n_steps:
            raise ValueError(f"{name}={n} must be smaller than the model's horizon of "
                             f"{n_steps} steps")
    return n_given, given


def output_folder(path: str) -> Path:
    """The folder a command writes its tables and figures to, made (and checked writable)
    before anything is scored."""
    folder = Path(path)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"output_dir={path} cannot be made: {exc}") from None
    if not os.access(folder, os.W_OK):
        raise ValueError(f"output_dir={path} cannot be written to")
    return folder


def check_settings(cfg: DictConfig) -> None:
    """The scoring settings, checked before any data is read or model run (a bad one would
    fail deep inside scoring, or silently score something else: a negative n slices)."""
    check_count("n_given", cfg.n_given, minimum=1)
    if cfg.get("given") is not None:
        check_counts("given", cfg.given)
    check_count("n_samples", cfg.n_samples, minimum=2)
    check_count("latency_calls", cfg.latency_calls, minimum=1)
    if not isinstance(cfg.get("bootstrap"), Mapping):
        raise TypeError(f"bootstrap must be a mapping of resamples and level (e.g. "
                        f"bootstrap.resamples=1000), got {cfg.get('bootstrap')!r}")
    check_count("bootstrap.resamples", cfg.bootstrap.resamples, minimum=MIN_RESAMPLES)
    level = cfg.bootstrap.level
    if isinstance(level, bool) or not isinstance(level, int | float) or not 0 < level < 1:
        raise ValueError(f"bootstrap.level must be a number in (0, 1), got {level!r}")
    check_count("seed", cfg.seed, minimum=0, maximum=MAX_SEED)  # (not None: scoring is seeded)


def score_predictor(predictor: Predictor, flights: list[tuple[np.ndarray, np.ndarray]],
                    ids: list[str], cfg: DictConfig) -> FlightEvaluation:
    """Forecast and score every flight given cfg.n_given observations and for each n of the
    error-vs-given curve (cfg.given, default 5, 10, 15, ...; it ends with the longest flight),
    and time single predictions."""
    if flights[0][1].shape[1] != predictor.dim:
        raise ValueError(f"the data has D = {flights[0][1].shape[1]} but the model predicts "
                         f"D = {predictor.dim}")
    n_given, given = curve_given(cfg, predictor.n_steps)
    longest = max(metrics.usable_lengths(flights, predictor.horizon))
    vs_given = {n: scoring.score_flights(predictor, flights, n, cfg.n_samples, cfg.seed)
                for n in given if n < longest}
    times, pos = flights[0]  # one real query
    latency = metrics.latency_ms(predictor, times[:n_given], pos[:n_given],
                                 times[0] + np.arange(n_given, predictor.n_steps) * predictor.dt,
                                 cfg.n_samples, cfg.latency_calls)
    main = vs_given.get(n_given) or scoring.score_flights(predictor, flights, n_given,
                                                          cfg.n_samples, cfg.seed)
    return FlightEvaluation(list(ids), main, vs_given, latency)


def summarise(evaluation: FlightEvaluation, predictor: Predictor,
              cfg: DictConfig) -> dict[str, Any]:
    """The headline numbers of an evaluation, each with its bootstrap interval over flights
    (cfg.bootstrap), the curves, the calibration curve and the per-flight totals they come
    from (for pooling and paired comparisons), as plain numbers and lists (JSON-ready)."""
    n_given = evaluation.main.n_given
    totals = evaluation.main.totals(n_steps=predictor.n_steps, last_steps=END_STEPS)
    totals.update({f"error_given{n}": s.totals()["error"]
                   for n, s in evaluation.vs_given.items() if s.scored()})
    level, resamples = float(cfg.bootstrap.level), int(cfg.bootstrap.resamples)

    def value(name: str) -> float:  # NaN where nothing was scored (no flight that long)
        sums, counts = totals[name]
        return float(sums.sum() / counts.sum()) if counts.sum() else float("nan")

    def ci(name: str) -> list[float]:
        if np.count_nonzero(totals[name][1]) < 2:  # one scored flight: no interval
            return [float("nan"), float("nan")]
        return list(scoring.bootstrap_ci(*totals[name], level, resamples, cfg.seed))

    future = metrics.concat([f for f in evaluation.main.future if f is not None])
    horizon = metrics.by_step(future, int(future.step.max()))  # (steps ahead, in time)
    crps_names = [k for k in totals if k.startswith("crps_")]
    vs_given = [n for n in evaluation.vs_given if f"error_given{n}" in totals]
    levels = np.asarray(scoring.DEFAULT_LEVELS)
    return {
        "kind": predictor.kind,
        "n_given": n_given,
        "n_flights": len(evaluation.main.scored()),
        "error_mean": value("error"),
        "error_end": value("error_end"),
        "loglik_mean": value("loglik"),
        "energy_mean": value("energy"),
        "crps_mean": {k.removeprefix("crps_"): value(k) for k in crps_names},
        "coverage": {k: value(k) for k in metrics.NOMINAL},
        "coverage_nominal": metrics.NOMINAL,
        "ci": {"level": level, **{k: ci(k) for k in (*HEADLINE, *crps_names)}},
        "calibration": {"nominal": levels.tolist(),
                        "observed": scoring.central_coverage(future.z, levels).tolist()},
        "latency_ms": evaluation.latency_ms,
        "horizon": {k: [None if np.isnan(x) else float(x) for x in v]
                    for k, v in horizon.items()},
        "vs_given": {"n": vs_given,
                     "error": [value(f"error_given{n}") for n in vs_given],
                     "ci": [ci(f"error_given{n}") for n in vs_given]},
        "flights": {"ids": evaluation.ids,
                    "totals": {k: {"sum": v[0].tolist(), "count": v[1].tolist()}
                               for k, v in totals.items()}},
        "dt": predictor.dt,
    }


def evaluate_predictor(predictor: Predictor, flights: list[tuple[np.ndarray, np.ndarray]],
                       cfg: DictConfig, ids: list[str] | None = None) -> dict[str, Any]:
    """All metrics of one model on `flights` (named by `ids`, default their indices)."""
    ids = ids if ids is not None else [str(i) for i in range(len(flights))]
    return summarise(score_predictor(predictor, flights, ids, cfg), predictor, cfg)


@dataclass(frozen=True)
class _TestFlights:
    """The test flights of cfg.data, their ids (recorded ids, else index and content: see
    `_content_ids`), the data's split (None for data without ids) and grid."""

    flights: list[tuple[np.ndarray, np.ndarray]]
    ids: list[str]
    split: dict[str, Any] | None
    spec: DataSpec


def _flights(cfg: DictConfig) -> _TestFlights:
    silence_benign_warnings()
    dm = instantiate(cfg, "data")
    dm.setup("test")
    flights = flight_arrays(dm, "test")
    if not flights:
        raise ValueError("the test set is empty")
    split = dm.split()
    return _TestFlights(flights, split["test"] if split else _content_ids(flights), split,
                        dm.spec)


def _content_ids(flights: list[tuple[np.ndarray, np.ndarray]]) -> list[str]:
    """Ids of flights that have none (simulated): index and a digest of the flight, so that a
    paired comparison of saved results finds two test sets of other flights (another
    data.seed) different, as it does recorded ids."""
    return [f"{i}:{hashlib.sha256(t.tobytes() + x.tobytes()).hexdigest()[:12]}"
            for i, (t, x) in enumerate(flights)]


def _check_scorable(predictor: Predictor, ckpt: str, run_id: str | None, cfg: DictConfig,
                    test: _TestFlights) -> None:
    """The test flights scored here must be on the model's grid and none of those it trained or
    validated on."""
    test.spec.check_model_grid(predictor.n_steps, predictor.dt, predictor.dim)
    curve_given(cfg, predictor.n_steps)
    split, ids = test.split, test.ids
    if split is not None:
        check_unseen(run_split(ckpt, run_id, cfg.tracking_uri), split, ids, ("train", "val"),
                     "scored here")


def _scalar_metrics(result: dict[str, Any]) -> dict[str, float]:
    """eval/* metrics: every headline number with its interval (eval/<name>_low, _high), and
    the latency."""
    ci, v = result["ci"], result["vs_given"]
    rows = [("error_mean", result["error_mean"], ci["error"]),
            ("error_end", result["error_end"], ci["error_end"]),
            ("loglik_mean", result["loglik_mean"], ci["loglik"]),
            ("energy_mean", result["energy_mean"], ci["energy"])]
    rows += [(f"crps_{k}", x, ci[f"crps_{k}"]) for k, x in result["crps_mean"].items()]
    rows += [(f"coverage_{k}", x, ci[k]) for k, x in result["coverage"].items()]
    rows += [(f"error_given{n}", e, b) for n, e, b in zip(v["n"], v["error"], v["ci"],
                                                            strict=True)]
    out = {}
    for name, value, (low, high) in rows:
        out[f"eval/{name}"], out[f"eval/{name}_low"], out[f"eval/{name}_high"] = value, low, high
    out["eval/latency_median_ms"] = result["latency_ms"]["median"]
    out["eval/latency_p99_ms"] = result["latency_ms"]["p99"]
    return out


def _log_to_mlflow(tracking_uri: str, experiment: str, run_id: str | None,
                   values: dict[str, float], files: list[Path], name: str,
                   root_dir: str, derived: dict[str, str] | None = None) -> None:
    """`values` and `files` into the model's run, or a new run of `experiment` (created with
    its files where training's go, `tvae.config.artifact_location`: MLflow's default is a
    folder relative to the working directory, outside a sqlite store). A checkpoint changed
    after its run (`derived`, e.g. by tvae-calibrate) gets a new run too, tagged with the
    model's run: its scores would have replaced those of the run's own model."""
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=tracking_uri)
    tags = {}
    if run_id is not None and derived:
        log.info("the checkpoint was changed after its run (%s): its results go to a new run "
                 "of experiment %r", derived.get("by"), experiment)
        tags = {"model_run_id": run_id, "derived_by": str(derived.get("by")),
                "derived_from": str(derived.get("from"))}
        run_id = None
    if run_id is not None and not run_exists(tracking_uri, run_id):  # (a checkpoint copied
        log.warning("the model's MLflow run %s is not in %s (or deleted): the results go to "
                    "a new run of experiment %r", run_id, tracking_uri, experiment)  # away)
        run_id = None
    if run_id is None:
        exp = client.get_experiment_by_name(experiment)
        exp_id = exp.experiment_id if exp else client.create_experiment(
            experiment, artifact_location=artifact_location(tracking_uri, root_dir))
        run_id = client.create_run(exp_id, run_name=name, tags=tags).info.run_id
        client.set_terminated(run_id, "FINISHED")
    for k, v in values.items():
        client.log_metric(run_id, k, v)
    for f in files:
        client.log_artifact(run_id, str(f), experiment)
    log.info("logged to MLflow run %s", run_id)


def evaluate(cfg: DictConfig) -> dict[str, Any]:
    """Score one model (checkpoint path or MLflow run id); returns its results."""
    with input_errors():  # (a bad setting, data file or checkpoint: its message)
        refs = [r for r in (cfg.get("ckpt"), cfg.get("run_id")) if r]
        if len(refs) != 1:
            raise ValueError("give exactly one model to evaluate: ckpt=<checkpoint path> or "
                             "run_id=<MLflow run id>")
        check_settings(cfg)
        ckpt, run_id = resolve_model(refs[0], cfg.tracking_uri)
        predictor = load_predictor(ckpt)
        test = _flights(cfg)
        _check_scorable(predictor, ckpt, run_id, cfg, test)
        out = output_folder(cfg.output_dir)
    result = evaluate_predictor(predictor, test.flights, cfg, test.ids)
    files = write_outputs({predictor.kind: result}, out)
    if cfg.log_to_mlflow:
        _log_to_mlflow(cfg.tracking_uri, cfg.task_name, run_id, _scalar_metrics(result), files,
                       f"eval-{predictor.kind}", cfg.paths.root_dir,
                       read_checkpoint(ckpt).get(DERIVED))
    log.info("\n%s", markdown_table({predictor.kind: result}))
    return result


def compare(cfg: DictConfig) -> dict[str, dict]:
    """Score several models on the same test flights, or gather saved results (e.g. of
    cross-validations, `+results.<name>=<results.json>`); one table, shared figures, and with
    `reference=<name>` every model's error relative to that one's."""
    with input_errors():  # (a bad setting, data file, results file or checkpoint)
        models = dict(cfg.get("models") or {})
        if cfg.get("experiment_tag"):
            tagged = _tagged_runs(cfg.tracking_uri, cfg.experiment_tag)
            _named_apart(models, tagged, "+models", f"experiment_tag={cfg.experiment_tag}")
            models.update(tagged)
        saved = dict(cfg.get("results") or {})
        _named_apart(models, saved, "the models to score", "+results")
        if not models and not saved:
            raise ValueError("nothing to compare: give +models.<name>=<ckpt or run id>, "
                             "experiment_tag=<tag> or +results.<name>=<results.json>")
        check_settings(cfg)
        reference = cfg.get("reference")
        if reference and reference not in {*models, *saved}:
            raise ValueError(f"reference={reference!r} names none of the models compared: "
                             f"{sorted({*models, *saved})}")
        robustness = _robustness_rows(cfg.get("robustness"))
        if robustness and not models:
            raise ValueError("robustness needs models to run (+models.<name>=...), not saved "
                             "results")
        results = {name: _saved_result(path, name) for name, path in saved.items()}
        given = {name: r["n_given"] for name, r in results.items()} | dict.fromkeys(models,
                                                                                    cfg.n_given)
        if len(set(given.values())) > 1:
            raise ValueError(f"the results were scored given different numbers of observations "
                             f"(n_given {given}): one table compares models on one n_given; "
                             f"set n_given or evaluate the saved ones again")
        test = _flights(cfg) if models else None
        predictors = {}
        for name, ref in models.items():  # every model checked before any is scored
            ckpt, run_id = resolve_model(ref, cfg.tracking_uri)
            predictors[name] = (ckpt, load_predictor(ckpt))
            _check_scorable(predictors[name][1], ckpt, run_id, cfg, test)
        if reference:  # (the flights of saved results are known: before anything is scored)
            ids = {name: r["flights"]["ids"] for name, r in results.items()} | \
                dict.fromkeys(models, test.ids if test else [])
            for name, own in ids.items():
                check_same_flights(own, ids[reference], f"{name}'s and {reference}'s")
        out = output_folder(cfg.output_dir)
    for name, (ckpt, predictor) in predictors.items():
        log.info("evaluating %s (%s)", name, ckpt)
        results[name] = evaluate_predictor(predictor, test.flights, cfg, test.ids)
    files = write_outputs(results, out)
    if reference:
        files.append(out / "ratios.md")
        files[-1].write_text(ratio_table(results, reference, cfg.bootstrap.level,
                                         cfg.bootstrap.resamples, cfg.seed))
        log.info("\n%s", files[-1].read_text())
    if robustness:
        files.append(out / "robustness.md")
        files[-1].write_text(robustness_table(models, test.flights, robustness, cfg))
        log.info("\n%s", files[-1].read_text())
    if cfg.log_to_mlflow:
        _log_to_mlflow(cfg.tracking_uri, cfg.task_name, None, {}, files,
                       "compare-" + "-".join(results), cfg.paths.root_dir)
    log.info("\n%s", markdown_table(results))
    return results


def _named_apart(first: dict[str, Any], second: dict[str, Any], first_what: str,
                 second_what: str) -> None:
    """One table row a name: a name given twice would have kept only one of the two."""
    both = sorted(set(first) & set(second))
    if both:
        raise ValueError(f"{both} named both by {first_what} and by {second_what}: one table "
                         f"row a name; give them other names")


# what a saved result must hold for the table, the figures and the ratios (`summarise`)
RESULT_KEYS = frozenset({"n_given", "n_flights", "error_mean", "error_end", "loglik_mean",
                         "energy_mean", "coverage", "ci", "calibration", "latency_ms",
                         "horizon", "vs_given", "flights", "dt"})


def _saved_result(path: str, name: str) -> dict[str, Any]:
    """One model's entry of a results.json (`tvae-eval`, `tvae-cv`): the only one, or `name`."""
    file = Path(path)
    if not file.is_file():
        raise FileNotFoundError(f"results.{name}={path}: no such file")
    try:
        saved = json_numbers(json.loads(file.read_text()))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"results.{name}={path} is not a results.json of tvae-eval or "
                         f"tvae-cv: {exc}") from None
    if not isinstance(saved, dict) or not saved or \
            not all(isinstance(r, dict) and r.keys() >= RESULT_KEYS for r in saved.values()):
        raise ValueError(f"results.{name}={path} is not a results.json of tvae-eval or "
                         f"tvae-cv: it needs one entry per model, each with "
                         f"{', '.join(sorted(RESULT_KEYS))}")
    if len(saved) == 1:
        return next(iter(saved.values()))
    if name not in saved:
        raise ValueError(f"results.{name}={path} holds {sorted(saved)}, not {name!r}")
    return saved[name]


def cross_validate(cfg: DictConfig) -> dict[str, Any]:
    """k-fold cross-validation over the flights of a recorded data set (cfg.eval.folds = k):
    k trainings of the configured model, each on the flights outside one fold (validation
    taken from them as usual) and scored on that fold. Every flight is a test flight once;
    the numbers and their bootstrap intervals pool all of them."""
    from datamodules import RealDataModule
    from datamodules.loaders import load_flights
    from tvae.train import run_training  # training is what cross-validation repeats

    with input_errors():  # (a bad setting or data file: its message)
        settings = OmegaConf.merge({"n_given": cfg.n_given, "n_samples": cfg.n_samples},
                                   cfg.eval)
        check_settings(settings)
        data = instantiate(cfg, "data")
        if not isinstance(data, RealDataModule):
            raise ValueError("eval.folds cross-validates recorded flights: use data=real (a "
                             "simulator gives as many test flights as asked, data.n_test)")
        if data.split_file:
            raise ValueError("data.split_file fixes one test set; cross-validation makes its "
                             "own")
        folds = check_count("eval.folds", settings.folds, minimum=2)
        curve_given(settings, data.n_steps)  # (the model's horizon is the data's grid)
        _, ids, _ = load_flights(data.path, **data.read_args)
    out = Path(cfg.paths.output_dir)
    parts, predictor = [], None
    for i, test_ids in enumerate(scoring.kfold_splits(ids, folds, settings.seed)):
        fold = copy.deepcopy(cfg)
        with open_dict(fold):
            fold.paths.output_dir = str(out / f"fold{i}")
            fold.data.split_file = str(out / f"fold{i}" / "test_flights.json")
            fold.tags = {**(cfg.get("tags") or {}), "cv_fold": i, "cv_folds": folds}
        Path(fold.data.split_file).parent.mkdir(parents=True, exist_ok=True)
        Path(fold.data.split_file).write_text(json.dumps({"test": test_ids}))
        log.info("fold %d of %d: %d test flights", i + 1, folds, len(test_ids))
        trained = run_training(fold)
        if trained.best_checkpoint is None:
            raise ConfigValueError("cross-validation needs the checkpoint callback "
                                   "(callbacks=default)")
        predictor = load_predictor(trained.best_checkpoint)
        test = _flights(fold)
        parts.append(score_predictor(predictor, test.flights, test.ids, settings))
    name = settings.get("name") or (cfg.get("tags") or {}).get("variant") or predictor.kind
    result = summarise(FlightEvaluation.concat(parts), predictor, settings)
    result["folds"] = folds
    files = write_outputs({name: result}, out)
    if settings.log_to_mlflow:
        _log_to_mlflow(cfg.paths.mlflow_uri, cfg.task_name, None, _scalar_metrics(result),
                       files, f"cv{folds}-{name}", cfg.paths.root_dir)
    log.info("\n%s", markdown_table({name: result}))
    return result


def _robustness_rows(rows: Any) -> list[tuple[float, float]]:
    """cfg.robustness as (dropped fraction, outlier fraction) pairs, checked."""
    if not rows:
        return []
    pairs = []
    for row in rows:
        pair = list(row) if isinstance(row, list | tuple) or OmegaConf.is_list(row) else [row]
        if len(pair) != 2 or not all(isinstance(x, int | float) and not isinstance(x, bool)
                                     and 0 <= x < 1 for x in pair):
            raise ValueError(f"robustness takes [dropped fraction, outlier fraction] pairs "
                             f"in [0, 1), e.g. robustness=[[0,0],[0.1,0]], got {row!r}")
        pairs.append((float(pair[0]), float(pair[1])))
    return pairs


def robustness_table(models: dict[str, str], flights, rows: list[tuple[float, float]],
                     cfg: DictConfig) -> str:
    """Mean future error given n_given observations when those are corrupted: one row per
    (missing rate, outlier rate) of `rows`, one column per model; a model that cannot
    predict some flight from what is left of its observations (the ball model needs 3) gets
    "–" there and a note saying why; any other error ends the comparison."""
    names = list(models)
    predictors = {n: load_predictor(resolve_model(models[n], cfg.tracking_uri)[0]) for n in names}
    lines = ["| dropped given obs | outliers in given obs | " + " | ".join(names) + " |",
             "|---|---|" + "---|" * len(names)]
    notes = []
    for missing, outliers in rows:
        cells = []
        for n in names:
            try:
                s = metrics.forecast_flights(predictors[n], flights, cfg.n_given, cfg.n_samples,
                                             cfg.seed, missing_rate=missing,
                                             outlier_rate=outliers)
            except TooFewObservationsError as exc:
                cells.append("–")
                notes.append(f"–: {n} at {missing:.0%} dropped, {outliers:.0%} outliers: {exc}")
                continue
            cells.append(f"{s.error.mean():.3f}")
        lines.append(f"| {missing:.0%} | {outliers:.0%} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + (f"\n\nmean error (m) over the observed future given the first "
                               f"{cfg.n_given} observations, of which the stated fractions "
                               "were dropped or replaced by uniform outliers.\n") + \
        "".join(f"\n{note}\n" for note in notes)


def _tagged_runs(tracking_uri: str, tag: str) -> dict[str, str]:
    """Newest finished training run per model among the runs tagged experiment=<tag>; the
    trainings of cross-validation folds (tag cv_fold) do not count: each saw other flights."""
    if missing := missing_store(tracking_uri):
        raise ValueError(f"experiment_tag={tag}: there is no MLflow store at {missing} "
                         f"(tracking_uri)")
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=tracking_uri)
    exps = [e.experiment_id for e in client.search_experiments()]
    runs = client.search_runs(exps, f"tags.experiment = '{tag}' and attributes.status = "
                              "'FINISHED'", order_by=["attributes.start_time DESC"])
    found: dict[str, str] = {}
    for run in (r for r in runs if "cv_fold" not in r.data.tags):
        name = run.data.tags.get("variant") or run.data.tags.get("model", run.info.run_id)
        found.setdefault(name, run.info.run_id)
    if not found:
        raise ValueError(f"no finished run tagged experiment={tag!r} in {tracking_uri}")
    return found


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="eval")
def main(cfg: DictConfig) -> float:
    try:
        return evaluate(cfg)["error_mean"]
    except SeenFlightsError as exc:
        raise SystemExit(f"tvae-eval: {exc}") from None


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="compare")
def compare_main(cfg: DictConfig) -> None:
    try:
        compare(cfg)
    except SeenFlightsError as exc:
        raise SystemExit(f"tvae-compare: {exc}") from None


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="cv")
def cv_main(cfg: DictConfig) -> float:
    return cross_validate(cfg)["error_mean"]


if __name__ == "__main__":
    main()
