"""``grasp-hbm``: the command-line tool.

    grasp-hbm demo --out DIR                     # the main job: simulate, learn, classify held out, report
    grasp-hbm simulate --out DATA                # raw demonstrations (+ DATA/truth.json)
    grasp-hbm run STUDY --data DATA --out RUN    # any study file: features, folds, priors, report
    grasp-hbm features --data DATA --out FEATURES.nc [--exclude s6]
    grasp-hbm fit --features FEATURES.nc --prior bdeu --out POSTERIOR.nc [--exclude s6]
    grasp-hbm classify --posterior POSTERIOR.nc --features FEATURES.nc --out RUN [--subjects s6]
    grasp-hbm evaluate --run RUN                 # RUN/metrics.json
    grasp-hbm report --run RUN                   # RUN/report/: report.html, report.md, figures

Formats are in ``docs/data-format.md`` and ``docs/metrics.md``. Every error is one line naming
what is wrong, with exit status 2; no command overwrites existing output unless ``--force``,
and outputs appear only once complete. Set ``GRASP_HBM_DEBUG=1`` to get the traceback of an
error instead of its one line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

#: trials per chunk of ``fit --data`` unless ``--chunk`` says otherwise
DEFAULT_CHUNK = 256


class UsageError(Exception):
    """A bad input found before any work: printed as one line, exit status 2."""


def _fail(msg: str) -> None:
    raise UsageError(msg)


def _check_out_file(path: Path, force: bool) -> None:
    _check_out_path(path)
    if path.is_dir():
        _fail(f"output {path} is a directory, not a file")
    if path.exists() and not force:
        _fail(f"output file {path} exists (use --force to replace it)")
    if not path.parent.is_dir():
        _fail(f"directory of the output file {path} does not exist")
    if not os.access(path.parent, os.W_OK | os.X_OK):
        _fail(f"cannot write into {path.parent} (Permission denied): choose another --out")


_INPUTS = ("data", "features", "posterior", "discretiser", "run", "truth")


def _not_an_input(out: Path, a) -> None:
    """The output is none of the command's inputs, holds none and is inside none: with
    ``--force`` it would be replaced, and the input lost."""
    o = Path(os.path.abspath(out))
    for name in _INPUTS:
        v = getattr(a, name, None)
        if not v:
            continue
        i = Path(os.path.abspath(v))
        try:
            i_real, o_real = i.resolve(), o.resolve()
        except OSError:
            i_real, o_real = i, o
        if o_real == i_real or o_real in i_real.parents:
            _fail(f"--out {out} is, or holds, the input --{name} {v}: writing it would replace the input; "
                  f"choose another --out")


def _check_out_path(out: Path) -> None:
    """Paths no output can take: a symbolic link (its target would be replaced, or the rename
    refused), the current directory, a path through a file."""
    if out.is_symlink():
        _fail(f"output {out} is a symbolic link{' to nothing' if not out.exists() else ''}; give the real "
              f"path (or remove the link)")
    try:
        if out.exists() and out.resolve() in (Path.cwd().resolve(), *Path.cwd().resolve().parents):
            _fail(f"output {out} is the current directory or one above it; give a folder of its own")
    except OSError:
        pass
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                _fail(f"output {out}: {parent} is a file, not a folder")
            break


def _write_file(path: Path, force: bool, write) -> Path:
    """One output file, whole or not at all, never replacing one another process wrote."""
    from hbm.outputs import OutputExists, write_file

    try:
        return write_file(path, write, force, say=_say)
    except OutputExists as e:
        _fail(str(e))


def _check_priors(names) -> tuple:
    from hbm.priors import NAMES as PRIORS

    out = []
    for n in names:
        if n.lower() not in PRIORS:
            _fail(f"unknown prior {n!r}; known priors: {', '.join(PRIORS)}")
        out.append(n.lower())
    return tuple(out)


_COUNTS = ("subjects", "reps", "samples", "warmup", "draws", "chains", "table_draws", "new_subject_draws",
           "oracle_draws", "num_warmup", "num_samples", "num_chains", "n_draws", "bootstrap", "devices")


def _devices(a):
    """``--devices`` as a tuple of JAX devices (None: one), checked against this process's
    devices before any work; an error says how many there are."""
    n = getattr(a, "devices", None)
    if n is None or n == 1:
        return None
    from hbm import shard

    try:
        return shard.devices_of(n)
    except ValueError as e:
        _fail(f"--devices {n}: {str(e).split(': ', 1)[-1]}")


def _devices_option(p) -> None:
    p.add_argument("--devices", type=int, default=None,
                   help="split the held-out queries' grasps over this many JAX devices (GPUs; on a CPU, "
                        "XLA_FLAGS=--xla_force_host_platform_device_count=N); the answers do not change")


def _target(text: str):
    """``--target-se``: a standard error in (0, 1), or ``none`` (a fixed budget)."""
    if text.strip().lower() == "none":
        return None
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1) or 'none', got {text!r}") from None
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1) or 'none', got {text!r}")
    return v


def _target_option(name: str, text: str):
    """A ``--target-se`` / ``--oracle-target-se`` value (``name`` its attribute), or the named error."""
    try:
        return _target(text)
    except argparse.ArgumentTypeError as e:
        _fail(f"--{name.replace('_', '-')}: {e}")


def _check_options(a) -> None:
    """Every numeric option in its range, before anything is read or written."""
    for n in _COUNTS:
        v = getattr(a, n, None)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and v < 1:
            flag = {"num_warmup": "warmup", "num_samples": "draws", "num_chains": "chains",
                    "n_draws": "table_draws"}.get(n, n) if a.command == "run" else n
            _fail(f"--{flag.replace('_', '-')} must be >= 1, got {v}")
    kappa = getattr(a, "kappa", None)
    if kappa is not None and not kappa > 0:
        _fail(f"--kappa must be > 0 (inf: every subject has the population tables), got {kappa}")
    pers = getattr(a, "persistence", None)
    if pers is not None and not 0 <= pers < 1:
        _fail(f"--persistence must be in [0, 1), got {pers}")
    if hasattr(a, "lasting"):
        a.lasting = resolve_lasting(a.lasting, getattr(a, "persistence", 0), bool(getattr(a, "study", None)))
    for n in ("target_se", "oracle_target_se"):
        if isinstance(getattr(a, n, None), str):
            setattr(a, n, _target_option(n, getattr(a, n)))
    seed = getattr(a, "seed", None)
    if seed is not None and not 0 <= seed < 2**63:
        _fail(f"--seed must be a non-negative integer below 2**63, got {seed}")


def _load_study(name):
    from hbm.study import StudyError, load

    try:
        return load(name)
    except StudyError as e:
        _fail(str(e))


def _staged(out: Path, force: bool, hint: str = " (use --force to replace it)"):
    """The output folder, checked now (before any work) and written whole at the end."""
    from hbm.outputs import OutputExists, StagedDir

    _check_out_path(out)
    try:
        staged = StagedDir(out, force, say=_say, hint=hint)
    except (OutputExists, NotADirectoryError) as e:
        _fail(str(e))
    parent = out.parent if out.parent != Path("") else Path(".")
    probe = parent
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not os.access(probe, os.W_OK | os.X_OK):
        _fail(f"cannot write into {probe} (Permission denied): choose another --out")
    return staged


def _load_data(path: Path, study):
    """A dataset file or directory, or a folder of CSV files (metadata.csv) read with the
    study's rig."""
    from features.data import from_csv, load

    from hbm import kinds

    if not path.exists():
        _fail(f"data {path} does not exist")
    if path.is_dir() and (path / "metadata.csv").is_file():
        return from_csv(path, study.rig if study is not None else None)
    if path.is_file():
        if path.name == "dataset.json":
            _fail(f"--data {path}: give the dataset folder ({path.parent}), not its index file")
        _require(path, kinds.DATASET, "--data")
    return load(path)


def _require(path: Path, kind: str, option: str, *more: str) -> Path:
    """``path`` exists and is a file of ``kind`` (or one of ``more``), by its kind marker."""
    from hbm import kinds

    try:
        kinds.require(path, kind, *more, option=option)
    except (kinds.KindError, FileNotFoundError) as e:
        _fail(str(e))
    return path


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------------
# subcommands


def cmd_demo(a) -> int:
    out = Path(a.out)
    staging = _staged(out, a.force)
    priors = _check_priors(a.priors)
    import jax
    import numpy as np

    from hbm import evaluation, pipeline, report

    devices = _devices(a)
    t_start = time.perf_counter()
    k_sim, k_loso = jax.random.split(jax.random.key(a.seed))
    with staging as tmp:
        _say(f"[1/5] simulating {a.subjects} subjects x every condition of the paper's study x {a.reps} repetitions "
             f"({a.samples} samples at 30 Hz) ...")
        t0 = time.perf_counter()
        sim = evaluation.simulate(k_sim, a.subjects, a.reps, a.samples, a.kappa, a.persistence,
                                  lasting=evaluation.paper_lasting() if a.lasting is None else a.lasting)
        t_sim = time.perf_counter() - t0
        _say(f"[2/5] extracting features of {len(sim.dataset)} trials ...")
        t0 = time.perf_counter()
        items = evaluation.continuous_features(sim.dataset)
        t_feat = time.perf_counter() - t0
        _say(f"[3/5] study 'paper', leave-one-subject-out with priors {', '.join(priors)} ...")
        mc = {"num_warmup": a.warmup, "num_samples": a.draws, "num_chains": a.chains}
        res = evaluation.loso(sim.network, items, k_loso, priors=priors, truth=sim.truth, n_draws=a.table_draws,
                              new_subject_draws=a.new_subject_draws, oracle_draws=a.oracle_draws, mcmc=mc,
                              target_se=a.target_se, oracle_target_se=a.oracle_target_se,
                              progress=not a.no_progress, devices=devices)
        res.timings = {"simulate_s": t_sim, "continuous_features_s": t_feat, **res.timings}
        res.settings["simulation"] = sim.settings
        res.settings["seed"] = a.seed
        _say("[4/5] scoring ...")
        m = pipeline.scores(res, np.random.default_rng(a.seed), n_boot=a.bootstrap)
        pipeline.save(res, tmp)
        evaluation.save_simulation_truth(sim, tmp / "truth.json")
        _say("[5/5] figures and report ...")
        figs = report.make_figures(res, m, tmp, sim.population)
        m["timings_s"]["total_s"] = time.perf_counter() - t_start
        (tmp / "metrics.json").write_text(json.dumps(m, indent=1))
        report.write(tmp, m, figs)
    _summary(m)
    print(f"wrote {out}/report.html, report.md, metrics.json and figures in {m['timings_s']['total_s']:.0f} s")
    return 0


def _summary(m) -> None:
    """The run's headline: the best prior's scores of the first target, beside the reference."""
    cmp_ = m["comparison"]
    best, t = cmp_["best_prior"], cmp_["target"]
    x = m["priors"][best][cmp_["semantics"]][t]
    ref = m.get("reference")
    o = m["references"][ref][t] if ref else None
    vs = (lambda k: f" ({ref} {o[k]:.3f})") if o else (lambda k: "")
    print(f"best prior {best}: held-out accuracy of {t} {x['accuracy']:.3f}{vs('accuracy')}, "
          f"log loss {x['log_loss']:.3f}{vs('log_loss')}, ECE {x['ece']:.3f}")


def cmd_simulate(a) -> int:
    out = Path(a.out)
    study = _load_study(a.study) if a.study else None
    staging = _staged(out, False, hint=" (simulate never replaces a dataset: choose another --out)")
    import jax

    from features.data import save, to_csv
    from hbm import evaluation

    with staging as tmp:
        if study is None:
            _say(f"simulating {a.subjects} subjects x 16 conditions x {a.reps} repetitions ...")
            sim = evaluation.simulate(jax.random.key(a.seed), a.subjects, a.reps, a.samples, a.kappa, a.persistence,
                                      lasting=evaluation.paper_lasting() if a.lasting is None else a.lasting)
            dataset, settings = sim.dataset, sim.settings
        else:
            from features.simulate import simulate_study

            _say(f"simulating study {study.name!r}: {a.subjects} subjects x {a.reps} repetitions of every "
                 f"combination of {', '.join(lab.variable for lab in study.labels)} ...")
            sim = simulate_study(study, jax.random.key(a.seed), a.subjects, a.reps, a.samples, a.kappa,
                                 persistence=a.persistence)
            dataset, pop, own = sim.dataset, sim.population, sim.subject_tables
            settings = {"study": study.name, "subjects": a.subjects, "repetitions": a.reps, "n_samples": a.samples,
                        "kappa": a.kappa, "persistence": a.persistence, "trials": len(dataset)}
        if a.csv:
            to_csv(dataset, tmp / "csv")
            for p in (tmp / "csv").iterdir():
                os.replace(p, tmp / p.name)
            (tmp / "csv").rmdir()
        else:
            save(dataset, tmp / "dataset.nc")
        if study is None:
            evaluation.save_simulation_truth(sim, tmp / "truth.json", settings | {"seed": a.seed})
        else:
            evaluation.save_truth(pop, own, tmp / "truth.json", settings | {"seed": a.seed})
    print(f"wrote {len(dataset)} trials to {out} ({'CSV files' if a.csv else 'dataset.nc'}; truth in "
          f"{out / 'truth.json'})")
    return 0


def cmd_features(a) -> int:
    out = Path(a.out)
    _check_out_file(out, a.force)
    data_dir = Path(a.data)
    study = _load_study(a.study) if a.study else None
    from features.extract import Discretiser, extract
    from hbm import kinds

    if a.discretiser:
        _require(Path(a.discretiser), kinds.DISCRETISER, "--discretiser", kinds.FEATURES)
    disc = Discretiser.load(Path(a.discretiser)) if a.discretiser else None
    ds = _load_data(data_dir, study)
    if a.exclude:
        unknown = [s for s in a.exclude if s not in ds.subjects]
        if unknown:
            _fail(f"--exclude: subject(s) {unknown} not in {data_dir}; it has {list(ds.subjects)}")
    _say(f"extracting features of {len(ds)} trials ...")
    if study is not None:
        from features import spec as fspec
        from hbm.pipeline import check_dataset

        check_dataset(study, ds)
        if disc is None:
            _, disc = fspec.extract(ds.select(exclude=a.exclude) if a.exclude else ds, study.features)
        fs, _ = fspec.extract(ds, discretiser=disc)
    else:
        if disc is None:
            _, disc = extract(ds.select(exclude=a.exclude) if a.exclude else ds, method=a.method)
        fs, _ = extract(ds, discretiser=disc)
    # one file: the discretiser that made the codes is inside it (attribute "discretiser"),
    # so features and edges are written together or not at all
    _write_file(out, a.force, lambda tmp: fs.to_netcdf(tmp, engine="h5netcdf"))
    print(f"wrote {out} ({fs.sizes['trial']} trials x {fs.sizes['time']} samples, with its discretiser)")
    return 0


def _load_features(path: Path, study=None, option: str = "--features"):
    import xarray as xr

    from features.spec import check_codes
    from hbm import kinds

    _require(path, kinds.FEATURES, option)
    try:
        with xr.open_dataset(path, engine="h5netcdf") as ds:
            fs = ds.load()
    except (OSError, ValueError) as e:
        _fail(f"{path}: not a readable features file ({e})")
    default = study is None
    if default:
        from hbm import study as hs

        study = hs.paper()
    needed = ("mask", "t") + study.features.names
    missing = [v for v in needed if v not in fs]
    if missing:
        hint = ""
        if default and "features" in fs.attrs:
            hint = "; it holds another study's features: pass that study with --study"
        _fail(f"{path}: not a features file of study {study.name!r} (missing {missing}){hint}")
    if "subject" not in fs.coords or "trial" not in fs.coords:
        _fail(f"{path}: the features have no trial or subject coordinate")
    for v in needed[2:]:
        if "states" not in fs[v].attrs:
            _fail(f"{path}: feature {v!r} has no 'states' attribute (its level names); it was not written by "
                  f"'grasp-hbm features'")
    check_codes(fs, str(path))
    return fs


def _select(fs, path, subjects=None, exclude=None):
    import numpy as np

    known = sorted(set(str(s) for s in fs["subject"].values))
    for s in list(subjects or []) + list(exclude or []):
        if s not in known:
            _fail(f"subject {s!r} is not in {path}; it has {known}")
    sj = fs["subject"].values.astype(str)
    keep = np.ones(len(sj), bool)
    if subjects:
        keep &= np.isin(sj, list(subjects))
    if exclude:
        keep &= ~np.isin(sj, list(exclude))
    if not keep.any():
        _fail(f"no trials left in {path} after selecting subjects")
    return fs.isel(trial=np.flatnonzero(keep))


def _study_or_paper(a):
    """The ``--study`` of a command, else the paper's (whose features the default
    ``grasp-hbm features`` extracts)."""
    from hbm import study as hs

    return _load_study(a.study) if a.study else hs.paper()


def _fit_stream(a, out: Path, prior: str) -> int:
    """``fit --data``: a conjugate posterior streamed from a dataset file, chunk by chunk, and
    the discretiser it was coded with (``OUT`` with ``.discretiser.json``)."""
    from features import data as fd
    from hbm import kinds, pipeline

    data_path = Path(a.data)
    disc_out = out.with_name(out.stem + ".discretiser.json")
    _check_out_file(disc_out, a.force)
    chunk = DEFAULT_CHUNK if a.chunk is None else a.chunk
    if chunk < 1:
        _fail(f"--chunk must be >= 1, got {chunk}")
    if data_path.is_dir() and (data_path / fd.DATASET_FILE).is_file():
        data_path = data_path / fd.DATASET_FILE
    if not data_path.is_file():
        _fail(f"--data {a.data}: streaming needs a dataset file (.nc, from 'simulate', 'convert' or "
              f"features.data.StoreWriter); CSV folders and per-trial directories: convert them first")
    _require(data_path, kinds.DATASET, "--data")
    study = _study_or_paper(a)
    try:
        with fd.open_store(data_path) as store:
            if a.exclude:
                store.indices(exclude=a.exclude)  # unknown subjects: an error before any work
            post, disc = pipeline.fit_stream(study, store, prior, exclude=a.exclude or None, chunk=chunk,
                                             progress=not a.no_progress)
            n = len(store.indices(exclude=a.exclude or None))
    except fd.DataError as e:
        _fail(str(e))
    from hbm.outputs import OutputExists, write_files

    try:  # the two belong together: both or neither
        write_files([(out, lambda tmp: post.save(tmp, overwrite=True)),
                     (disc_out, lambda tmp: disc.save(tmp, overwrite=True))], a.force, say=_say)
    except OutputExists as e:
        _fail(str(e))
    print(f"wrote {out} and {disc_out} (study {study.name}, prior {prior}, {n} trials streamed {chunk} at a time)")
    return 0


def cmd_fit(a) -> int:
    out = Path(a.out)
    _check_out_file(out, a.force)
    (prior,) = _check_priors([a.prior])
    if (a.features is None) == (a.data is None):
        _fail("fit needs exactly one of --features (a features file) and --data (a dataset file, streamed)")
    _not_an_input(out, a)
    if a.data:
        return _fit_stream(a, out, prior)
    if a.chunk is not None:
        _fail("--chunk applies to --data (a dataset file read a chunk of trials at a time); a --features file "
              "is read whole: leave --chunk out")
    fs_path = Path(a.features)
    study = _study_or_paper(a)
    fs = _select(_load_features(fs_path, study if a.study else None), fs_path, exclude=a.exclude)
    import dataclasses

    import jax

    from hbm import pipeline

    study = dataclasses.replace(study, inference={**dict(study.inference), "num_warmup": a.warmup,
                                                  "num_samples": a.draws, "num_chains": a.chains})
    if study.latent or prior == "hierarchical":  # minutes of NUTS: say so (a conjugate fit takes a second)
        _say(f"study {study.name}: prior {prior} on {fs.sizes['trial']} trials, NUTS ({a.chains} chains x "
             f"{a.warmup} + {a.draws})" + (f" with {', '.join(study.latent)} summed out" if study.latent else ""))
    try:
        post = pipeline.fit_features(study, fs, prior, jax.random.key(a.seed), progress=not a.no_progress)
    except ValueError as e:
        _fail(f"{fs_path}: {e}")
    from hbm.learn import DirichletPosterior

    if isinstance(post, DirichletPosterior):
        _write_file(out, a.force, lambda tmp: post.save(tmp, overwrite=True))
    else:
        _write_file(out, a.force, lambda tmp: (tmp.unlink(), post.save(tmp)))
    print(f"wrote {out} (study {study.name}, prior {prior}, {fs.sizes['trial']} trials)")
    return 0


def cmd_classify(a) -> int:
    out = Path(a.out)
    staging = _staged(out, a.force)
    devices = _devices(a)                 # before any file is read
    fs_path = Path(a.features)
    study = _study_or_paper(a)
    fs = _load_features(fs_path, study if a.study else None)
    if a.subjects:
        fs = _select(fs, fs_path, subjects=a.subjects)
    from hbm import kinds

    post_path = _require(Path(a.posterior), kinds.POSTERIOR, "--posterior")
    import jax

    from hbm import pipeline
    from hbm.fit import load_posterior
    from hbm.outputs import safe_name

    try:
        post = load_posterior(post_path)
    except (OSError, ValueError, KeyError) as e:
        _fail(f"{post_path}: not a posterior file ({e})")
    try:
        safe_name(post.prior or "posterior", f"{post_path}: prior")
    except ValueError as e:
        _fail(f"{e}; the file's hbm_prior attribute is not a prior name")
    if post.network != study.network:
        _fail(f"{post_path}: the posterior is of network {post.network.name!r}, not the study's "
              f"{study.network.name!r}; " + ("pass its study with --study" if not a.study else
                                              "fit it with 'grasp-hbm fit --study'"))
    with staging as tmp:
        _say(f"study {study.name}: classifying {fs.sizes['trial']} trials ({', '.join(study.targets)}) ...")
        res = pipeline.classify(study, post, fs, jax.random.key(a.seed), n_draws=a.draws, devices=devices)
        pipeline.save(res, tmp)
    print(f"wrote {out}/predictions.nc ({len(res.trial_ids)} trials; targets {', '.join(study.targets)}; "
          f"semantics {', '.join(study.semantics)})")
    return 0


def cmd_run(a) -> int:
    out = Path(a.out)
    devices = _devices(a)                 # before the study or any data is read
    # given as text, so that 'none' (a fixed budget) overrides too
    over = {k: _target_option(k, getattr(a, f"{k}_text")) for k in ("target_se", "oracle_target_se")
            if getattr(a, f"{k}_text") is not None}
    study = _load_study(a.study)
    priors = _check_priors(a.priors) if a.priors else study.priors
    over.update({k: getattr(a, k) for k in ("num_warmup", "num_samples", "num_chains", "n_draws", "new_subject_draws",
                                            "bootstrap") if getattr(a, k) is not None})
    if over or a.priors:  # the study's own checks see the options too
        import dataclasses

        from hbm.study import StudyError

        named = sorted(over) + (["priors"] if a.priors else [])
        try:
            study = dataclasses.replace(study, inference={**dict(study.inference), **over}, priors=tuple(priors),
                                        source=f"{study.source} (with options {named})")
        except StudyError as e:
            _fail(str(e).replace("[inference] ", "option: "))
    data = Path(a.data)
    staging = _staged(out, a.force)
    if a.truth == "none":  # no references, even where DATA/truth.json exists
        truth_path = None
    else:
        truth_path = Path(a.truth) if a.truth else (data / "truth.json" if (data / "truth.json").is_file() else None)
    import jax
    import numpy as np

    from hbm import pipeline, report
    from hbm.evaluation import load_truth, stationary_tables

    dataset = _load_data(data, study)
    from hbm.pipeline import check_dataset

    check_dataset(study, dataset)
    truth = None
    if truth_path is not None:
        from hbm import kinds

        _require(truth_path, kinds.TRUTH, "--truth")
        truth = load_truth(truth_path)
        try:  # the same check pipeline.run makes, here before anything is written
            pipeline._truth_network(study, truth)
        except ValueError as e:
            _fail(f"{truth_path}: {e}; is it the truth of another study? (--truth none runs without references)")
        _say(f"true tables from {truth_path}: the references population_plugin, own_tables"
             f"{' and oracle_new_subject' if truth.get('kappa') is not None and pipeline._finite_kappa(truth['kappa']) else ''}"
             f" are computed")
    if truth is not None:
        unknown = sorted(set(dataset.subjects) - set(truth["subjects"]))
        if unknown:
            _fail(f"{truth_path}: no true tables for subject(s) {unknown}")
    t0 = time.perf_counter()
    with staging as tmp:
        res = pipeline.run(study, dataset, jax.random.key(a.seed), priors=priors, truth=truth, full_fit=True,
                           progress=not a.no_progress, devices=devices)
        _say("[3/3] scores, figures and report ...")
        m = pipeline.scores(res, np.random.default_rng(a.seed))
        m["timings_s"]["total_s"] = time.perf_counter() - t0
        pipeline.save(res, tmp)
        (tmp / "metrics.json").write_text(json.dumps(m, indent=1))
        report.write(tmp, m, report.make_figures(res, m, tmp, None if truth is None else stationary_tables(truth)))
        if truth_path is not None:
            from hbm.evaluation import save_truth

            save_truth(truth["population"], truth["subjects"], tmp / "truth.json", truth.get("settings"),
                       network=truth.get("network"), kappa=truth["kappa"] if isinstance(truth.get("kappa"), dict)
                       else None, stationary=truth.get("stationary"))
    _summary(m)
    print(f"wrote {out}/report.html, report.md, metrics.json, predictions.nc in {m['timings_s']['total_s']:.0f} s")
    return 0


def _check_run(run: Path) -> None:
    """``run`` is a run folder: its predictions are a run's (a study run's, or an older demo's)."""
    from hbm import kinds

    if not run.is_dir():
        _fail(f"run directory {run} does not exist" if not run.exists() else f"--run {run} is not a directory")
    f = run / "predictions.nc"
    if not f.is_file():
        _fail(f"{f} does not exist: not a run folder (run 'grasp-hbm demo', 'run' or 'classify' first)")
    try:
        kinds.require(f, kinds.PREDICTIONS, kinds.PAPER_PREDICTIONS, option="--run")
    except kinds.KindError as e:
        _fail(str(e))


def _load_run(run: Path):
    from hbm import pipeline

    _check_run(run)
    try:
        return pipeline.load_run(run)
    except (FileNotFoundError, ValueError) as e:  # these name their file already
        _fail(str(e))
    except (OSError, KeyError) as e:
        _fail(f"{run}/predictions.nc: unreadable ({type(e).__name__}: {e})")


def _study_metrics(res, seed, n_boot, run: Path | None = None):
    import numpy as np

    from hbm import pipeline

    if n_boot is None and run is not None and (run / "metrics.json").is_file():
        try:  # rescoring keeps the run's own number of resamples
            n_boot = json.loads((run / "metrics.json").read_text(encoding="utf-8-sig")).get("settings", {}).get(
                "bootstrap")
        except (OSError, ValueError, AttributeError):
            n_boot = None
        if isinstance(n_boot, bool) or not isinstance(n_boot, int) or n_boot < 1:
            n_boot = None

    for t, codes in res.truth.items():
        if (codes < 0).any():
            _fail(f"trial {res.trial_ids[int((codes < 0).argmax())]!r} has no label for the target {t!r}; "
                  f"scores need it")
    return pipeline.scores(res, np.random.default_rng(seed), n_boot=n_boot)


def _dump(m) -> str:
    return json.dumps(m, indent=1)


def cmd_evaluate(a) -> int:
    run = Path(a.run)
    target = run / "metrics.json"
    _check_run(run)
    _check_out_file(target, a.force)
    res = _load_run(run)
    m = _study_metrics(res, a.seed, a.bootstrap, run)
    _write_file(target, a.force, lambda tmp: tmp.write_text(_dump(m)))
    for p, d in m["priors"].items():
        for sem, x in d.items():
            if isinstance(x, dict):
                print(f"{p:13s} {sem:5s} " + "  ".join(f"{t}: accuracy {x[t]['accuracy']:.3f} log_loss "
                                                    f"{x[t]['log_loss']:.3f} ece {x[t]['ece']:.3f}"
                                                    for t in m["targets"]))
    print(f"wrote {target}")
    return 0


def _read_metrics(mpath: Path, needed=()):
    """A run's metrics.json, with the fields the report reads (None where there is none)."""
    from hbm import kinds

    if not mpath.exists():
        return None
    found = kinds.kind_of(mpath)
    if found != kinds.METRICS:
        _fail(f"{mpath} is {kinds.describe(found)}; the report needs {kinds.describe(kinds.METRICS)} "
              f"(rewrite it with 'grasp-hbm evaluate --run {mpath.parent} --force')")
    m = json.loads(mpath.read_text(encoding="utf-8-sig"))
    missing = [k for k in needed if k not in m]
    if missing:
        _fail(f"{mpath}: no {missing} in it; rewrite it with 'grasp-hbm evaluate --run {mpath.parent} --force'")
    return m


def cmd_report(a) -> int:
    from hbm import kinds

    run = Path(a.run)
    _check_run(run)
    out = Path(a.out) if a.out else run / "report"
    staging = _staged(out, a.force)
    res = _load_run(run)
    m = _read_metrics(run / "metrics.json", ("priors", "comparison", "targets", "folds"))
    if m is None:
        m = _study_metrics(res, a.seed, a.bootstrap)
    truth = None
    if (run / "truth.json").exists():
        from hbm.evaluation import load_truth, stationary_tables

        _require(run / "truth.json", kinds.TRUTH, "truth")
        try:
            truth = stationary_tables(load_truth(run / "truth.json"))
        except ValueError as e:
            _fail(str(e))
    from hbm import report

    with staging as tmp:
        report.write(tmp, m, report.make_figures(res, m, tmp, truth))
        (tmp / "metrics.json").write_text(_dump(m))
    print(f"wrote {out}/report.html, report.md and figures")
    return 0


# ------------------------------------------------------------------------------------------------


def _sim_args(p, reps=3):
    p.add_argument("--subjects", type=int, default=6, help="number of subjects (default 6)")
    p.add_argument("--reps", type=int, default=reps, help="repetitions of every condition (default %(default)s)")
    p.add_argument("--samples", type=int, default=90, help="samples per trial (default 90: 3 s at the paper's 30 Hz; a study's "
                                                                 "at its own features rate)")
    p.add_argument("--kappa", type=float, default=50.0, help="subject concentration around the population tables")
    p.add_argument("--persistence", type=float, default=0.0, help="persistence rho in [0, 1): a sample repeats the last levels with probability rho (a "
                        "dynamic study's network: each level with its own lag stays with probability rho more)")
    p.add_argument("--lasting", nargs="+", default=None, metavar="VAR=RHO",
                   help="the paper's simulation: these sample-level levels last, each with its own lag (default: "
                        "the paper study file's [simulation] lasting, V=0.9: a velocity level lasts >= 1/(1-0.9) "
                        "samples, 0.33 s, on average; the per-sample marginals kept); the references use that "
                        "generating network. 'none': samples independent given the trial, Eq. 1's own assumption")
    p.add_argument("--seed", type=int, default=0, help="seed of everything random (default 0)")


def resolve_lasting(given, persistence: float = 0.0, own_model: bool = False):
    """``--lasting`` checked before any work (:class:`UsageError` naming what is wrong): the
    levels that last, ``{}`` for none, or ``None`` for the paper study file's ``[simulation]``
    default (:func:`hbm.evaluation.paper_lasting`, read where the simulation runs). Without
    ``--lasting``, a sample ``persistence`` or a study's own model (``own_model``: ``--study``,
    or a script's sweep over persistence) means nothing lasts."""
    if given is None:
        return {} if persistence or own_model else None
    out = _lasting(given)
    if out and persistence:
        _fail("--lasting and --persistence are two models of lasting levels: give one")
    if out and own_model:
        _fail("--lasting is for the paper's simulation; a study's own dynamic network lasts with --persistence")
    if out:
        from hbm.networks import eq1

        try:
            eq1().lasting(tuple(out))
        except ValueError as e:
            _fail(f"--lasting: {e}")
    return out


def _lasting(values) -> dict:
    """``--lasting VAR=RHO ...`` as ``{VAR: rho}`` (``none``: nothing lasts)."""
    if list(values) == ["none"]:
        return {}
    out = {}
    for v in values:
        name, eq, rho = str(v).partition("=")
        try:
            r = float(rho)
        except ValueError:
            r = None
        if not eq or not name or r is None or not 0 <= r < 1:
            _fail(f"--lasting {v!r}: expected VAR=RHO with RHO in [0, 1) (e.g. V=0.9), or 'none'")
        if name in out:
            _fail(f"--lasting: {name!r} is given twice")
        out[name] = r
    return out


def _shipped() -> list:
    return sorted(p.stem for p in (Path(__file__).parent / "studies").glob("*.toml"))


class _Parser(argparse.ArgumentParser):
    """Option errors are one line too (the usage is one --help away)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def parser() -> argparse.ArgumentParser:
    from hbm.priors import NAMES as PRIORS

    ap = _Parser(prog="grasp-hbm", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=_Parser)

    p = sub.add_parser("demo", help="simulate, learn with every prior, classify held-out subjects, report",
                       description="The main job on built-in simulated data: raw streams -> features -> every "
                                   "prior -> leave-one-subject-out classification -> metrics.json, report.html, "
                                   "report.md and PNG figures in --out.")
    p.add_argument("--out", required=True, help="output directory (must be empty unless --force)")
    p.add_argument("--force", action="store_true", help="write into a non-empty --out")
    _sim_args(p)
    p.add_argument("--priors", nargs="+", default=list(PRIORS), help=f"priors to compare (default: {' '.join(PRIORS)})")
    p.add_argument("--warmup", type=int, default=300, help="NUTS warmup per chain (hierarchical prior)")
    # 1,000: the worst of a fit's ~2,000 R-hats stays <= 1.01 at the demo's mixing (250 give 1.02 for
    # perfectly mixed chains; docs/results.md, "R-hat <= 1.01")
    p.add_argument("--draws", type=int, default=1000, help="NUTS draws per chain (hierarchical prior)")
    p.add_argument("--chains", type=int, default=4, help="NUTS chains")
    p.add_argument("--table-draws", type=int, default=400, help="Monte Carlo budget per answer, pooled priors: table draws, or particles "
                                                                       "per hypothesis where a latent sample variable is integrated")
    # 8,000: the worst seed's 95% quantile of the hierarchical se of P(true B) at 4,000 (0.0125,
    # docs/results.md) scaled by 1/sqrt(N) to <= 0.009, and the oracle's largest (0.0064) to <= 0.0045
    p.add_argument("--new-subject-draws", type=int, default=8000, help="the same for a new subject of the hierarchical prior")
    p.add_argument("--oracle-draws", type=int, default=8000,
                   help="the same for the reference oracle_new_subject (true tables and kappa)")
    # issue 10: the hierarchical answers' MC se of P(true B) <= 0.01 and the oracle's < 0.005
    p.add_argument("--target-se", default="0.01",
                   help="adaptive budget: grasps whose Monte Carlo error at their last sample is above this run "
                        "again with 4x the draws, up to 64x (default 0.01; 'none': fixed budgets)")
    p.add_argument("--oracle-target-se", default="0.005",
                   help="the same for the reference oracle_new_subject (default 0.005)")
    p.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples for the intervals")
    _devices_option(p)
    p.add_argument("--no-progress", action="store_true", help="no MCMC progress bar")
    p.set_defaults(fn=cmd_demo)

    p = sub.add_parser("simulate", help="simulated raw demonstrations and their true tables",
                       description="Writes a dataset directory (docs/data-format.md) and truth.json in it.")
    p.add_argument("--out", required=True, help="dataset directory to create (must not exist or be empty)")
    p.add_argument("--study", help="simulate this study (a study file or a shipped name) instead of the paper's")
    p.add_argument("--csv", action="store_true", help="write CSV files (metadata.csv + one file per trial and "
                                                      "stream) instead of dataset.nc")
    _sim_args(p)
    p.set_defaults(fn=cmd_simulate)

    p = sub.add_parser("run", help="run a study: raw data -> held-out answers for its targets -> report",
                       description="Runs any study file (docs/studies.md): features, folds, every prior, the "
                                   "targets' answers after every sample, scores and report.html in --out. Shipped "
                                   "studies: " + ", ".join(_shipped()) + ".")
    p.add_argument("study", help="study file (.toml or .json) or the name of a shipped study")
    p.add_argument("--data", required=True, help="dataset file or directory, or a folder of CSV files "
                                                 "(metadata.csv) recorded with the study's rig")
    p.add_argument("--out", required=True, help="run directory to write (must be empty unless --force)")
    p.add_argument("--priors", nargs="+", help="override the study's priors")
    p.add_argument("--truth", help="true tables (truth.json of a simulation) for the reference answers; "
                                   "default DATA/truth.json where it exists; 'none': no references")
    p.add_argument("--bootstrap", type=int, default=None, help="bootstrap resamples (default: the study's)")
    for flag, key in (("--warmup", "num_warmup"), ("--draws", "num_samples"), ("--chains", "num_chains"),
                      ("--table-draws", "n_draws"), ("--new-subject-draws", "new_subject_draws")):
        p.add_argument(flag, type=int, dest=key, help=f"override the study's inference.{key}")
    for flag, key, what in (("--target-se", "target_se", "the priors' trial-semantics answers"),
                            ("--oracle-target-se", "oracle_target_se", "the oracle's reference answers")):
        p.add_argument(flag, dest=f"{key}_text", metavar="SE",
                       help=f"override the study's inference.{key}: grasps of {what} whose Monte Carlo error "
                            f"at their last sample is above SE rerun with 4x the draws, up to 64x (the paper "
                            f"semantics and tempered answers keep fixed budgets); 'none': a fixed budget")
    p.add_argument("--seed", type=int, default=0, help="seed of everything random (default 0)")
    p.add_argument("--force", action="store_true", help="replace a non-empty --out as a whole")
    _devices_option(p)
    p.add_argument("--no-progress", action="store_true", help="no MCMC progress bar")
    p.set_defaults(fn=cmd_run)

    p = sub.add_parser("features", help="raw dataset -> discrete features (NetCDF)",
                       description="Extracts F1..F3, X, V (and the labelled power level P) on a 30 Hz grid. The "
                                   "discretiser is fitted on the data (without --exclude subjects) and stored inside "
                                   "the output, or applied unchanged from --discretiser.")
    p.add_argument("--data", required=True, help="dataset file or directory, or a CSV folder (with --study)")
    p.add_argument("--out", required=True, help="features file to write (.nc)")
    p.add_argument("--study", help="extract this study's features (a study file or shipped name); default the paper's")
    p.add_argument("--discretiser", help="apply this discretiser instead of fitting one: a features file (its "
                                         "edges) or a discretiser JSON")
    p.add_argument("--exclude", nargs="+", default=[], help="subjects left out of fitting the discretiser")
    p.add_argument("--method", choices=("range", "quantile"), default="range", help="level edges (default range)")
    p.add_argument("--force", action="store_true", help="replace existing output files")
    p.set_defaults(fn=cmd_features)

    p = sub.add_parser("fit", help="learn the tables of a study's network (default the paper's Eq. 1) with a prior",
                       description="Conjugate posterior for uniform, jeffreys, bdeu, k2, informative; hierarchical "
                                   "NUTS for hierarchical. Writes a NetCDF posterior.")
    p.add_argument("--features", help="labelled features file (.nc)")
    p.add_argument("--data", help="or a dataset file (.nc), streamed a chunk of trials at a time in bounded "
                                  "memory: the study's features and counts, for a conjugate prior (writes the "
                                  "discretiser beside --out)")
    p.add_argument("--chunk", type=int, help=f"trials per chunk with --data (default {DEFAULT_CHUNK})")
    p.add_argument("--prior", required=True, help=f"one of {', '.join(PRIORS)}")
    p.add_argument("--study", help="learn this study's network from its labels (latent variables summed out by "
                                   "NUTS); default the paper's study (Eq. 1)")
    p.add_argument("--out", required=True, help="posterior file to write (.nc)")
    p.add_argument("--exclude", nargs="+", default=[], help="subjects to hold out of the fit")
    p.add_argument("--warmup", type=int, default=500)
    p.add_argument("--draws", type=int, default=1000)
    p.add_argument("--chains", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--force", action="store_true", help="replace an existing output file")
    p.set_defaults(fn=cmd_fit)

    p = sub.add_parser("classify", help="a study's targets (default the paper's B and S) along every grasp",
                       description="Answers after every sample with the table uncertainty integrated out; a "
                                   "hierarchical posterior answers for a new subject. Writes RUN/predictions.nc.")
    p.add_argument("--posterior", required=True, help="posterior file from 'fit'")
    p.add_argument("--features", required=True, help="features file (.nc)")
    p.add_argument("--study", help="answer this study's targets (its posterior from 'fit --study'); default the "
                                   "paper's study")
    p.add_argument("--out", required=True, help="run directory to write (must be empty unless --force)")
    p.add_argument("--subjects", nargs="+", help="classify only these subjects' trials")
    p.add_argument("--draws", type=int, default=None, help="evaluations per answer (default the study's n_draws; "
                                                           "new_subject_draws for a hierarchical posterior)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--force", action="store_true")
    _devices_option(p)
    p.set_defaults(fn=cmd_classify)

    p = sub.add_parser("evaluate", help="scores of a run -> RUN/metrics.json",
                       description="accuracy, log loss, Brier, ECE, time to decision, per subject, with bootstrap "
                                   "intervals (docs/metrics.md).")
    p.add_argument("--run", required=True, help="run directory (from 'demo', 'run' or 'classify')")
    p.add_argument("--bootstrap", type=int, default=None,
                   help="bootstrap resamples (default: the run's, as its metrics.json says, else the study's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--force", action="store_true", help="replace an existing metrics.json")
    p.set_defaults(fn=cmd_evaluate)

    p = sub.add_parser("report", help="figures, report.md and self-contained report.html of a run")
    p.add_argument("--run", required=True, help="run directory (from 'classify', 'run' or 'demo')")
    p.add_argument("--out", help="report folder to write (default RUN/report; must be empty unless --force)")
    p.add_argument("--bootstrap", type=int, default=None,
                   help="bootstrap resamples when the run has no metrics.json (default: the study's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--force", action="store_true", help="replace an existing report folder as a whole")
    p.set_defaults(fn=cmd_report)
    return ap


def _terminate(signum, frame):
    """SIGTERM ends the process at once, after removing this process's staging and releasing
    the names it claimed (``hbm.outputs.abandon_all``). Raising an exception instead is not
    enough: one raised while Python runs a finaliser or a callback is ignored, and the run
    would go on."""
    from hbm.outputs import abandon_all

    abandon_all()
    cmd = _CURRENT.get("command") or ""
    try:
        sys.stderr.write(f"grasp-hbm {cmd}: terminated (SIGTERM); unfinished output removed\n")
        sys.stderr.flush()
        sys.stdout.flush()
    finally:
        os._exit(128 + signum)


_CURRENT = {"command": None}


#: set when a run ended by a signal or an unexpected failure: :func:`entry` then leaves without
#: the interpreter's teardown, which can crash in native libraries (XLA, HDF5) left mid-call
_HARD_EXIT = {"rc": None}


def main(argv=None) -> int:
    import signal

    args = parser().parse_args(argv)
    _CURRENT["command"] = args.command
    debug = bool(os.environ.get("GRASP_HBM_DEBUG"))
    previous = None
    try:
        previous = signal.signal(signal.SIGTERM, _terminate)
    except ValueError:  # not the main thread (e.g. called from a notebook's worker thread)
        pass
    try:
        _check_options(args)
        from hbm import cache

        cache.enable()  # before anything compiles; imports nothing heavy (GRASP_HBM_CACHE=off: no cache)
        if getattr(args, "out", None):
            _not_an_input(Path(args.out), args)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*os.fork.*")
            return args.fn(args)
    except UsageError as e:
        print(f"grasp-hbm {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"grasp-hbm {args.command}: interrupted; no output was written", file=sys.stderr)
        _HARD_EXIT["rc"] = 130
        return 130
    except Exception as e:  # every failure is one line (DataError, StudyError: ValueErrors; OSError: files)
        if debug:
            raise
        print(f"grasp-hbm {args.command}: error: {_one_line(e, getattr(args, 'out', None))}", file=sys.stderr)
        if not isinstance(e, (ValueError, OSError)):
            _HARD_EXIT["rc"] = 2
        return 2
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _one_line(e: BaseException, out=None) -> str:
    """A one-line message: the error's own for our errors and for OSError (with the file's
    name); for anything unexpected, its type and text and how to see the traceback."""
    if isinstance(e, OSError) and e.filename is not None:
        return f"{e.filename}: {e.strerror or type(e).__name__}"
    msg = str(e).splitlines()[0] if str(e) else ""
    if isinstance(e, (ValueError, OSError)):
        return msg or type(e).__name__
    if any(k in msg for k in ("errno = 27", "errno = 28", "File too large", "No space left")):
        return (f"{out or 'the output'}: writing failed (no space left on the device, or the file too large: "
                f"{msg[:120]}); nothing was kept")
    return (f"{type(e).__name__}: {msg} (an unexpected failure: set GRASP_HBM_DEBUG=1 for the traceback and "
            f"please report it)")


def entry() -> None:
    rc = main()
    if _HARD_EXIT["rc"] is not None:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    sys.exit(rc)


if __name__ == "__main__":
    entry()
