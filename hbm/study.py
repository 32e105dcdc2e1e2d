"""Studies as data: one file declares everything a held-out evaluation needs.

A study file (TOML, read with the standard library's ``tomllib``, or the same structure as JSON)
has these parts; ``docs/studies.md`` has complete examples and :func:`paper` /
``hbm/studies/*.toml`` are the shipped ones.

=============  ====================================================================================
``name``       the study's name (reports, run folders)
``rig``        the sensors (:class:`features.rig.Rig` as a table), or ``"paper"``
``features``   ``rate`` (Hz) and one table per measured variable (:class:`features.spec.Feature`),
               or ``"paper"``
``network``    the network (``name`` and a ``variables`` table as :func:`hbm.networks.from_spec`
               takes), or the name of a shipped one (``"eq1"``, ``"eq1_dynamic"``,
               ``"force_velocity"``, ``"five_fingers"``). A dynamic network (a lagged parent
               ``X[t-1]``) runs with the trial semantics (and the hierarchical prior only when nothing is
               latent)
``labels``     network variable -> metadata column: ``grasp = "grasp"``, or
               ``S = {column = "success", map = {"1" = "success", "0" = "failure"}}``
``latent``     variables the data do not have (learnt with them summed out)
``targets``    trial-level variables to query (their answers are scored)
``hidden``     labelled trial-level variables that are *not* evidence at test time (targets
               never are); every other labelled trial-level variable is evidence
``folds``      ``{kind = "loso"}`` (leave one subject out), ``{kind = "leave_label_out", label =
               "repetition"}``, ``{kind = "kfold", k = 5}``, or ``{kind = "given", test_subjects =
               [...]}``
``priors``     names from :data:`hbm.fit.PRIORS`
``semantics``  ``["trial"]`` and/or ``"paper"`` (:func:`hbm.infer.filter`)
``inference``  ``n_draws``, ``new_subject_draws``, ``new_subject_paper_draws`` (the paper
               semantics' draws per grasp for a new subject, from a mixture fitted to the grasp,
               :mod:`hbm.proposal`), ``num_warmup``, ``num_samples``, ``num_chains``,
               ``bootstrap``, ``bins``, ``threshold``, ``temper`` (a likelihood exponent per sample
               in (0, 1] for the trial semantics, or ``"auto"``: chosen in each fold from
               ``temper_grid`` by leaving one training subject out), ``target_se`` and
               ``oracle_target_se`` (an adaptive Monte Carlo budget for the trial semantics'
               collapsed answers -- conjugate and hierarchical posteriors, the oracle: the grasps
               whose error at their last sample is above it rerun with more draws,
               :func:`hbm.collapsed.predictive`; EM point tables, tempered answers and the paper
               semantics keep their fixed budgets)
``report``     ``examples``: named grasps whose belief the report draws, each picked by metadata
               (``mug_pour = {object = "mug", task = "pickup_pour"}``: the first trial matching)
``baselines``  learners the network is compared with on the same folds and features:
               ``"naive_bayes"``, ``"class_hmm"``, ``"logistic"`` (:mod:`hbm.baselines`)
``simulation`` how the study's own simulated data are drawn (``grasp-hbm demo`` for the paper's):
               ``lasting = {X = rho}``, sample-level variables whose level lasts, each with its
               own lag (:func:`hbm.evaluation.simulate`)
``goals``      targets the scores are read against, on the first target and the best prior:
               ``accuracy_gap`` and ``log_loss_gap`` (at most this far from the reference, the
               new-subject oracle where there is one), ``ece`` (at most this, for prior
               ``ece_prior``, default the best)
=============  ====================================================================================

Every variable of the network must be accounted for: a feature (per-sample evidence or a
per-sample label such as P from a power stream), a label (per-trial, from metadata), or latent.
:func:`load` / :meth:`Study.from_dict` check all of it and name the part and the variable.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

from features.rig import Rig, paper_rig
from features.spec import FeatureSpec, paper_features
from hbm.networks import Network, eq1, eq1_dynamic, five_fingers, force_velocity, from_spec, to_spec

SHIPPED_NETWORKS = {"eq1": eq1, "eq1_dynamic": eq1_dynamic, "force_velocity": force_velocity,
                    "five_fingers": five_fingers}
FOLD_KINDS = ("loso", "leave_label_out", "kfold", "given")
SEMANTICS = ("trial", "paper")
INFERENCE_DEFAULTS = {"n_draws": 400, "new_subject_draws": 4000, "new_subject_paper_draws": 1000, "oracle_draws": 4000, "num_warmup": 300, "num_samples": 250,
                      "num_chains": 4, "bootstrap": 1000, "bins": 10, "threshold": 0.9, "em_iterations": 300,
                      "latent_method": "em", "temper": 1.0, "target_se": None, "oracle_target_se": None,
                      "temper_grid": [1.0, 0.5, 0.3, 0.2, 0.1, 0.05, 0.03, 0.02, 0.01]}
STUDY_DIR = Path(__file__).parent / "studies"
#: the goals a study may declare (docs/studies.md)
GOALS = ("accuracy_gap", "log_loss_gap", "ece", "ece_prior")


def _applies(prior: str, net) -> bool:
    """Whether a named prior gives pseudo-counts for ``net`` (``informative`` needs the paper's P)."""
    from hbm import priors as _priors

    try:
        _priors.get(prior).concentration(net)
    except ValueError:
        return False
    return True


def _exponent(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and 0 < v <= 1


class StudyError(ValueError):
    """An invalid study declaration; the message names the file, the part and the variable."""


@dataclass(frozen=True)
class Label:
    """A network variable read from a metadata column, with an optional value -> state map."""

    variable: str
    column: str
    map: tuple[tuple[str, str], ...] = ()

    def state_of(self, value: str) -> str:
        return dict(self.map).get(value, value)


@dataclass(frozen=True)
class Folds:
    kind: str = "loso"
    label: str | None = None
    k: int = 5
    seed: int = 0
    test_subjects: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        d = {"kind": self.kind}
        if self.kind == "leave_label_out":
            d["label"] = self.label
        if self.kind == "kfold":
            d.update(k=self.k, seed=self.seed)
        if self.kind == "given":
            d["test_subjects"] = list(self.test_subjects)
        return d


@dataclass(frozen=True)
class Study:
    """A validated study declaration (see the module docstring)."""

    name: str
    rig: Rig
    features: FeatureSpec
    network: Network
    labels: tuple[Label, ...]
    latent: tuple[str, ...]
    targets: tuple[str, ...]
    hidden: tuple[str, ...] = ()
    folds: Folds = field(default_factory=Folds)
    priors: tuple[str, ...] = ("uniform",)
    semantics: tuple[str, ...] = ("trial",)
    inference: Mapping = field(default_factory=dict)
    source: str = "<study>"
    examples: tuple[tuple[str, tuple[tuple[str, str], ...]], ...] = ()
    goals: Mapping = field(default_factory=dict)
    baselines: tuple[str, ...] = ()
    simulation: Mapping = field(default_factory=dict)

    def __post_init__(self):
        self.validate()

    # -- what plays which role ---------------------------------------------------------------
    @property
    def label_of(self) -> dict:
        return {lab.variable: lab for lab in self.labels}

    @property
    def evidence(self) -> tuple[str, ...]:
        """Variables given at query time: evidence features and labelled, non-target,
        non-hidden trial-level variables, in network order."""
        feats = set(self.features.evidence)
        trial = {lab.variable for lab in self.labels} - set(self.targets) - set(self.hidden)
        return tuple(n for n in self.network.names if n in feats or n in trial)

    @property
    def sample_labels(self) -> tuple[str, ...]:
        """Per-sample training labels read from streams (label features)."""
        return tuple(f.name for f in self.features.features if f.label)

    def setting(self, name: str):
        return {**INFERENCE_DEFAULTS, **dict(self.inference)}[name]

    @property
    def nuts(self):
        """The study's NUTS settings (:class:`hbm.fit.NutsSettings`)."""
        from hbm.fit import NutsSettings

        return NutsSettings(num_warmup=self.setting("num_warmup"), num_samples=self.setting("num_samples"),
                            num_chains=self.setting("num_chains"))

    # -- validation -----------------------------------------------------------------------------
    def _fail(self, part: str, msg: str):
        raise StudyError(f"{self.source}: [{part}] {msg}")

    def validate(self) -> None:
        net = self.network
        try:
            self.features.check(self.rig)
        except ValueError as e:
            self._fail("features", str(e))
        feats = {f.name: f for f in self.features.features}
        for name, f in feats.items():
            if name not in net:
                self._fail("features", f"feature {name!r} is not a variable of network {net.name!r} "
                                       f"(variables: {net.names})")
            v = net[name]
            if v.plate != "sample":
                self._fail("features", f"feature {name!r} is per sample, but the network's {name!r} is trial-level")
            if tuple(f.states) != tuple(v.states):
                self._fail("features", f"feature {name!r} has states {tuple(f.states)}, the network's variable "
                                       f"{v.states}; declare the same states (low to high) in both")
        seen = {}
        for lab in self.labels:
            if lab.variable not in net:
                self._fail("labels", f"{lab.variable!r} is not a variable of network {net.name!r} (variables: "
                                     f"{net.names})")
            if net.plate(lab.variable) != "trial":
                self._fail("labels", f"{lab.variable!r} is per sample; a per-sample label is read from a stream: "
                                     f"declare it under [features] with label = true and method = \"codes\"")
            if lab.variable in feats:
                self._fail("labels", f"{lab.variable!r} is both a feature and a label")
            unknown = [s for _, s in lab.map if s not in net[lab.variable].states]
            if unknown:
                self._fail("labels", f"{lab.variable!r}: map gives state(s) {unknown} that the network's variable "
                                     f"does not have ({net[lab.variable].states})")
            seen[lab.variable] = lab
        for n in self.latent:
            if n not in net:
                self._fail("latent", f"{n!r} is not a variable of network {net.name!r}")
            if n in feats or n in seen:
                self._fail("latent", f"{n!r} is latent but also declared as a feature or label")
        for v in net.variables:
            if v.name not in feats and v.name not in seen and v.name not in self.latent:
                self._fail("network", f"variable {v.name!r} is neither a feature, a label nor latent; say where its "
                                      f"values come from (or declare it latent = [{v.name!r}])")
        latent_trial = [n for n in self.latent if net.plate(n) == "trial"]
        if latent_trial:
            self._fail("latent", f"trial-level latent variables {latent_trial} are not supported yet; only "
                                 f"per-sample variables (such as a power level) can be latent")
        if not self.targets:
            self._fail("targets", "name at least one trial-level variable to query")
        for t in self.targets:
            if t not in net:
                self._fail("targets", f"{t!r} is not a variable of network {net.name!r}")
            if net.plate(t) != "trial":
                self._fail("targets", f"{t!r} is per sample; targets are trial-level variables")
            if t not in seen:
                self._fail("targets", f"{t!r} has no label to score against; map it to a metadata column under "
                                      f"[labels]")
        for h in self.hidden:
            if h not in seen:
                self._fail("hidden", f"{h!r} is not a labelled variable")
        if len(set(self.targets)) != len(self.targets):
            self._fail("targets", f"repeated target in {self.targets}")
        if self.folds.kind not in FOLD_KINDS:
            self._fail("folds", f"kind must be one of {FOLD_KINDS}, got {self.folds.kind!r}")
        if self.folds.kind == "leave_label_out" and not self.folds.label:
            self._fail("folds", "kind 'leave_label_out' needs label = \"<metadata column>\"")
        if self.folds.kind == "kfold" and (isinstance(self.folds.k, bool) or not isinstance(self.folds.k, int)
                                           or self.folds.k < 2):
            self._fail("folds", f"k must be an integer >= 2, got {self.folds.k!r}")
        if self.folds.kind == "given" and not self.folds.test_subjects:
            self._fail("folds", "kind 'given' needs test_subjects = [...]")
        from hbm.fit import PRIORS

        if not self.priors:
            self._fail("priors", "name at least one prior")
        for p in self.priors:
            if p not in PRIORS:
                self._fail("priors", f"unknown prior {p!r}; known: {PRIORS}")
        if "informative" in self.priors:
            from hbm import priors as _priors

            try:
                _priors.get("informative").concentration(net)
            except ValueError as e:
                self._fail("priors", f"'informative' does not apply to network {net.name!r}: {e}")
        if not self.semantics or any(s not in SEMANTICS for s in self.semantics):
            self._fail("semantics", f"each must be one of {SEMANTICS}, got {self.semantics}")
        if net.dynamic:
            lags = net.lag_links
            if "paper" in self.semantics:
                self._fail("semantics", f"network {net.name!r} is dynamic ({lags}): the paper's recursion treats "
                                        f"every sample as a fresh instance and has no previous sample; use "
                                        f"semantics = [\"trial\"]")
            from hbm import priors as _priors

            hier = [p for p in self.priors if _priors.get(p).hierarchical]
            if hier and self.latent:
                pooled = ", ".join(p for p in PRIORS if not _priors.get(p).hierarchical and _applies(p, net))
                self._fail("priors", f"{hier} on network {net.name!r} with latent {list(self.latent)}: the "
                                     f"hierarchical model of a dynamic network ({lags}) with a latent chain is not "
                                     f"built yet; use a pooled prior ({pooled}), or label the latent variables")
        unknown = sorted(set(self.inference) - set(INFERENCE_DEFAULTS))
        if unknown:
            self._fail("inference", f"unknown setting(s) {unknown}; known: {sorted(INFERENCE_DEFAULTS)}")
        for k, v in self.inference.items():
            if k in ("bins", "n_draws", "new_subject_draws", "new_subject_paper_draws", "oracle_draws", "num_samples", "num_chains", "bootstrap",
                     "em_iterations"):
                if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                    self._fail("inference", f"{k} must be an integer >= 1, got {v!r}")
            elif k == "num_warmup":
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    self._fail("inference", f"{k} must be an integer >= 0, got {v!r}")
            elif k in ("target_se", "oracle_target_se"):
                if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < 1):
                    self._fail("inference", f"{k} must be a number in (0, 1) (the Monte Carlo standard error an "
                                            f"answer's budget grows to reach), got {v!r}")
            elif k == "threshold" and not (isinstance(v, (int, float)) and 0 < v < 1):
                self._fail("inference", f"threshold must be in (0, 1), got {v!r}")
            elif k == "latent_method" and v not in ("em", "nuts"):
                self._fail("inference", f"latent_method must be 'em' or 'nuts', got {v!r}")
            elif k == "temper" and v != "auto" and not _exponent(v):
                self._fail("inference", f"temper must be a number in (0, 1] (the likelihood exponent per sample) or "
                                        f"\"auto\" (chosen in each fold by leaving one training subject out), got {v!r}")
            elif k == "temper_grid" and (not isinstance(v, (list, tuple)) or not v or not all(map(_exponent, v))):
                self._fail("inference", f"temper_grid must be a non-empty list of numbers in (0, 1], got {v!r}")
        if "temper_grid" in self.inference and self.setting("temper") != "auto":
            self._fail("inference", "temper_grid is the exponents temper = \"auto\" chooses from; set temper = "
                                    "\"auto\" or drop temper_grid")
        if self.setting("temper") != 1.0 and "trial" not in self.semantics:
            self._fail("inference", "temper applies to the trial semantics (the paper's recursion has no likelihood "
                                    "to temper); add \"trial\" to semantics")
        names = [n for n, _ in self.examples]
        if len(set(names)) != len(names):
            self._fail("report", f"repeated example name in {names}")
        for n, match in self.examples:
            if not match:
                self._fail("report", f"example {n!r}: give at least one metadata column = value to pick it by")
        from hbm import baselines as _baselines

        try:
            _baselines.check(self.baselines)
        except ValueError as e:
            self._fail("baselines", str(e))
        if len(set(self.baselines)) != len(self.baselines):
            self._fail("baselines", f"repeated baseline in {list(self.baselines)}")
        unknown = sorted(set(self.goals) - set(GOALS))
        if unknown:
            self._fail("goals", f"unknown goal(s) {unknown}; known: {list(GOALS)}")
        for k, v in self.goals.items():
            if k == "ece_prior":
                if v not in PRIORS:  # a run without it skips the goal (priors can be overridden)
                    self._fail("goals", f"ece_prior {v!r} is not a prior; known: {PRIORS}")
            elif isinstance(v, bool) or not isinstance(v, (int, float)) or not (v >= 0 and v < float("inf")):
                self._fail("goals", f"{k} must be a finite number >= 0, got {v!r}")
        unknown = sorted(set(self.simulation) - {"lasting"})
        if unknown:
            self._fail("simulation", f"unknown setting(s) {unknown}; known: ['lasting']")
        lasting = self.simulation.get("lasting", {})
        if not isinstance(lasting, Mapping):
            self._fail("simulation", "lasting: expected a table variable = rho")
        for v, rho in lasting.items():
            if v not in self.network.names or self.network.plate(v) != "sample":
                self._fail("simulation", f"lasting: {v!r} is not a sample-level variable of network "
                                         f"{self.network.name!r}")
            if isinstance(rho, bool) or not isinstance(rho, (int, float)) or not 0 <= rho < 1:
                self._fail("simulation", f"lasting: {v} = {rho!r}; rho must be a number in [0, 1)")

    # -- plain data -------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        feats = {"rate": self.features.rate, **self.features.to_dict()["features"]}
        return {"name": self.name, "rig": self.rig.to_dict(), "features": feats,
                "network": {"name": self.network.name, "variables": to_spec(self.network)},
                "labels": {lab.variable: ({"column": lab.column, "map": dict(lab.map)} if lab.map else lab.column)
                           for lab in self.labels},
                "latent": list(self.latent), "targets": list(self.targets), "hidden": list(self.hidden),
                "folds": self.folds.to_dict(), "priors": list(self.priors), "semantics": list(self.semantics),
                "inference": dict(self.inference),
                "report": {"examples": {n: dict(m) for n, m in self.examples}}, "goals": dict(self.goals),
                "baselines": list(self.baselines),
                "simulation": {k: dict(v) if isinstance(v, Mapping) else v for k, v in self.simulation.items()}}

    @classmethod
    def from_dict(cls, d: Mapping, source: str = "<study>") -> "Study":
        def fail(part, msg):
            raise StudyError(f"{source}: [{part}] {msg}")

        if not isinstance(d, Mapping):
            fail("study", "expected a table")
        known = {"name", "description", "rig", "features", "network", "labels", "latent", "targets", "hidden",
                 "folds", "priors", "semantics", "inference", "report", "goals", "baselines", "simulation"}
        unknown = sorted(set(d) - known)
        if unknown:
            fail("study", f"unknown part(s) {unknown}; known: {sorted(known)}")
        for part in ("rig", "features", "network", "labels", "targets"):
            if part not in d:
                fail(part, "missing")
        try:
            rig = paper_rig() if d["rig"] == "paper" else Rig.from_dict(d["rig"])
        except (ValueError, TypeError) as e:
            fail("rig", str(e))
        f = d["features"]
        try:
            if f == "paper":
                spec = paper_features()
            elif isinstance(f, Mapping):
                rate = f.get("rate", 30.0)
                spec = FeatureSpec.from_dict({"rate": rate, "features": {k: v for k, v in f.items() if k != "rate"}})
            else:
                fail("features", f"expected a table or \"paper\", got {f!r}")
        except (ValueError, TypeError) as e:
            if isinstance(e, StudyError):
                raise
            fail("features", str(e))
        nd = d["network"]
        try:
            if isinstance(nd, str):
                if nd not in SHIPPED_NETWORKS:
                    fail("network", f"unknown shipped network {nd!r}; shipped: {sorted(SHIPPED_NETWORKS)} (or "
                                    f"declare one with a [network.variables] table)")
                net = SHIPPED_NETWORKS[nd]()
            elif isinstance(nd, Mapping) and isinstance(nd.get("variables"), Mapping):
                net = from_spec(nd["variables"], name=str(nd.get("name", d.get("name", "network"))))
            else:
                fail("network", "expected the name of a shipped network or a table with 'variables'")
        except (ValueError, TypeError, KeyError, AttributeError) as e:
            if isinstance(e, StudyError):
                raise
            fail("network", str(e))
        labels = []
        if not isinstance(d["labels"], Mapping):
            fail("labels", "expected a table: network variable = metadata column")
        for var, spec_ in d["labels"].items():
            if isinstance(spec_, str):
                labels.append(Label(var, spec_))
            elif isinstance(spec_, Mapping) and isinstance(spec_.get("column"), str):
                m = spec_.get("map", {})
                if not isinstance(m, Mapping):
                    fail("labels", f"{var!r}: map must be a table value = state")
                labels.append(Label(var, spec_["column"], tuple((str(k), str(v)) for k, v in m.items())))
            else:
                fail("labels", f"{var!r}: expected a column name or {{column = ..., map = {{...}}}}")
        fo = d.get("folds", {"kind": "loso"})
        if isinstance(fo, str):
            fo = {"kind": fo}
        if not isinstance(fo, Mapping):
            fail("folds", "expected a table with 'kind'")
        unknown = sorted(set(fo) - {"kind", "label", "k", "seed", "test_subjects"})
        if unknown:
            fail("folds", f"unknown setting(s) {unknown}")
        folds = Folds(str(fo.get("kind", "loso")), fo.get("label"), fo.get("k", 5), int(fo.get("seed", 0)),
                      tuple(str(s) for s in fo.get("test_subjects", ())))

        def names(part, default=()):
            v = d.get(part, default)
            if isinstance(v, str):
                v = [v]
            if not isinstance(v, (list, tuple)) or not all(isinstance(x, str) for x in v):
                fail(part, f"expected a list of names, got {v!r}")
            return tuple(v)

        inference = d.get("inference", {})
        if not isinstance(inference, Mapping):
            fail("inference", "expected a table of settings")
        rep = d.get("report", {})
        if not isinstance(rep, Mapping) or sorted(set(rep) - {"examples"}):
            fail("report", "expected a table with 'examples' (and nothing else)")
        ex = rep.get("examples", {})
        if not isinstance(ex, Mapping) or not all(isinstance(m, Mapping) for m in ex.values()):
            fail("report", "examples: expected a table name = {column = value, ...}")
        for n, m in ex.items():
            for k, v in m.items():
                if isinstance(v, bool) or not isinstance(v, (str, int, float)):
                    fail("report", f"example {n!r}: {k} = {v!r}; a metadata value is a string or a number")
        examples = tuple((str(n), tuple((str(k), str(v)) for k, v in m.items())) for n, m in ex.items())
        goals = d.get("goals", {})
        if not isinstance(goals, Mapping):
            fail("goals", "expected a table of goals")
        simulation = d.get("simulation", {})
        if not isinstance(simulation, Mapping):
            fail("simulation", "expected a table of simulation settings")
        return cls(str(d.get("name", Path(source).stem)), rig, spec, net, tuple(labels), names("latent"),
                   names("targets"), names("hidden"), folds, names("priors", ("uniform",)),
                   names("semantics", ("trial",)), dict(inference), source, examples, dict(goals),
                   names("baselines"), {k: dict(v) if isinstance(v, Mapping) else v for k, v in simulation.items()})

    def save(self, path) -> Path:
        """As JSON (the same structure a TOML study file has)."""
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=1))
        return path


def load(path) -> Study:
    """A study from a ``.toml`` or ``.json`` file, or the name of a shipped study
    (:func:`shipped`)."""
    p = Path(path)
    if not p.exists() and str(path) in shipped():
        p = STUDY_DIR / f"{path}.toml"
    if not p.is_file():
        raise StudyError(f"{path}: no such study file (shipped studies: {', '.join(shipped())})")
    try:
        text = p.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise StudyError(f"{p}: unreadable ({type(e).__name__}: {e})") from None
    if p.suffix.lower() == ".json":
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise StudyError(f"{p}: line {e.lineno}, column {e.colno}: not valid JSON ({e.msg})") from None
    else:
        import tomllib

        try:
            d = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise StudyError(f"{p}: not valid TOML ({e})") from None
    return Study.from_dict(d, str(p))


def shipped() -> tuple[str, ...]:
    """Names of the study files that come with the package."""
    return tuple(sorted(p.stem for p in STUDY_DIR.glob("*.toml")))


def paper() -> Study:
    """The paper's simulated study (``hbm/studies/paper.toml``)."""
    return load(STUDY_DIR / "paper.toml")


__all__ = ["Study", "Label", "Folds", "StudyError", "load", "shipped", "paper", "FOLD_KINDS", "SEMANTICS",
           "INFERENCE_DEFAULTS", "GOALS"]
