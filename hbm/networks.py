"""Networks as data.

A :class:`Network` is a declaration: variables with ordered state labels and a plate, each with
an ordered tuple of parents. Everything else in the package -- table shapes, counts, the NumPyro
model, exact queries -- is derived from it, so a variant of the paper's model is a new
declaration, never new code.

Plates
------
``"trial"`` variables (B, S, O, T in Eq. 1) take one value per grasp demonstration;
``"sample"`` variables (P, F1..F3, X, V) take one value per time sample of it. A trial variable
may not have a sample-level parent: one value per trial cannot depend on many.

Conditional tables
------------------
``network.table_shape(name)`` is ``(*parent cards in declared order, own card)``: the table of
``P`` in Eq. 1 has shape ``(|B|, |S|, |O|, |T|, |P|)`` and ``table[b, s, o, t]`` is the
distribution of ``P`` given those parent states.

Time: lagged parents (a two-slice dynamic network)
--------------------------------------------------
A sample-level variable may also depend on the *previous sample's* value of itself or of another
sample-level variable, written ``"X[t-1]"`` among its parents: ``V | V[t-1], S, O, T`` makes the
velocity level persist. Such a network is *dynamic* (:attr:`Network.dynamic`); its samples are a
first-order Markov chain given the trial-level variables.

The first sample of a grasp has no previous sample. Its lagged parent takes the extra state
``"<start>"`` (:data:`START`, the last code), so the axis of ``X[t-1]`` in a table has
``|X| + 1`` entries and the rows at ``<start>`` are the initial distribution: one table per
variable still holds everything, and the same priors, counts and draws apply to it. Edges to
lagged parents cross time, so they never make a cycle.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

PLATES = ("trial", "sample")
#: Suffix of a lagged-parent reference: ``"V[t-1]"`` is V at the previous sample.
LAG = "[t-1]"
#: The state a lagged parent takes at the first sample of a grasp (its last code).
START = "<start>"


def lag_source(ref: str) -> str | None:
    """The variable a lagged reference ``"X[t-1]"`` points at (``"X"``), or None for a plain name."""
    return ref[:-len(LAG)] if isinstance(ref, str) and ref.endswith(LAG) else None

BEHAVIOURS = ("strong_sudden", "light_sudden", "strong_sustained", "light_sustained")
LEVELS = ("low", "medium", "high")

#: The index finger's three Tekscan regions, distal to proximal (F1, F2, F3 of the paper).
INDEX_REGIONS = ("F1", "F2", "F3")
#: Tekscan force regions of each finger for the five-finger variant; the thumb has two.
FINGER_REGIONS = {
    "thumb": ("distal", "proximal"),
    "index": ("distal", "middle", "proximal"),
    "middle": ("distal", "middle", "proximal"),
    "ring": ("distal", "middle", "proximal"),
    "little": ("distal", "middle", "proximal"),
}


@dataclass(frozen=True)
class Variable:
    """One discrete variable of a network.

    Attributes:
        name: identifier used everywhere (tables, evidence, data).
        states: ordered state labels; integer code ``k`` means ``states[k]``.
        plate: ``"trial"`` (one value per trial) or ``"sample"`` (one value per time sample).
        parents: ordered parent names; the order fixes the table's axis order.
        doc: what the variable means, for reports.
    """

    name: str
    states: tuple[str, ...]
    plate: str
    parents: tuple[str, ...] = ()
    doc: str = ""

    def __post_init__(self):
        object.__setattr__(self, "states", tuple(self.states))
        object.__setattr__(self, "parents", tuple(self.parents))

    @property
    def card(self) -> int:
        """Number of states."""
        return len(self.states)


@dataclass(frozen=True)
class Network:
    """A discrete Bayesian network with two plates, declared as data and validated on creation.

    Hashable and immutable, so it can be a static argument of jitted functions.

    Raises:
        ValueError: duplicate name, unknown parent, cycle, fewer than two states, unknown plate,
            a trial-level variable with a sample-level parent, a variable that is its own parent,
            repeated parent, or duplicate state labels -- each message names the variable.
    """

    variables: tuple[Variable, ...]
    name: str = "network"
    _index: dict = field(init=False, repr=False, compare=False, hash=False)
    _order: tuple = field(init=False, repr=False, compare=False, hash=False)
    _lags: dict = field(init=False, repr=False, compare=False, hash=False)

    def __post_init__(self):
        variables = tuple(self.variables)
        object.__setattr__(self, "variables", variables)
        index: dict[str, Variable] = {}
        for v in variables:
            if not isinstance(v, Variable):
                raise TypeError(f"network {self.name!r}: expected Variable, got {type(v).__name__}")
            if not isinstance(v.name, str) or not v.name.isidentifier():
                raise ValueError(f"variable {v.name!r}: name must be a Python identifier")
            if v.name in index:
                raise ValueError(f"variable {v.name!r}: duplicate name in network {self.name!r}")
            if v.card < 2:
                raise ValueError(f"variable {v.name!r}: needs at least 2 states, has {v.card}")
            if len(set(v.states)) != v.card:
                raise ValueError(f"variable {v.name!r}: duplicate state labels {v.states}")
            if v.plate not in PLATES:
                raise ValueError(f"variable {v.name!r}: plate must be one of {PLATES}, got {v.plate!r}")
            if len(set(v.parents)) != len(v.parents):
                raise ValueError(f"variable {v.name!r}: repeated parent in {v.parents}")
            if v.name in v.parents:
                raise ValueError(f"variable {v.name!r}: is its own parent (cycle)")
            index[v.name] = v
        lags: dict[str, Variable] = {}
        for v in variables:
            for p in v.parents:
                src = lag_source(p)
                if src is not None:
                    if src not in index:
                        raise ValueError(f"variable {v.name!r}: lagged parent {p!r} of unknown variable {src!r}")
                    if v.plate != "sample" or index[src].plate != "sample":
                        raise ValueError(
                            f"variable {v.name!r}: lagged parent {p!r} links two sample-level variables "
                            f"only (a trial-level variable has one value per trial, no previous sample)")
                    s = index[src]
                    lags[p] = Variable(p, s.states + (START,), "sample", (),
                                       f"{src} at the previous sample ({START} at a grasp's first)")
                    continue
                if "[" in str(p):
                    raise ValueError(f"variable {v.name!r}: parent {p!r} is not a variable; a lag is written "
                                     f"'X{LAG}' (first order only)")
                if p not in index:
                    raise ValueError(f"variable {v.name!r}: unknown parent {p!r}")
                if v.plate == "trial" and index[p].plate == "sample":
                    raise ValueError(
                        f"variable {v.name!r}: trial-level variable cannot have the "
                        f"sample-level parent {p!r}"
                    )
        object.__setattr__(self, "_index", index)
        object.__setattr__(self, "_lags", lags)
        object.__setattr__(self, "_order", _topological_order(variables))

    # -- lookup -------------------------------------------------------------------------------
    def __getitem__(self, name: str) -> Variable:
        """A variable by name; a lagged reference ``"X[t-1]"`` gives X's previous-sample copy (X's
        states then :data:`START`, no parents)."""
        try:
            return self._index[name]
        except KeyError:
            pass
        try:
            return self._lags[name]
        except KeyError:
            raise KeyError(f"unknown variable {name!r}; network {self.name!r} has {self.names}") from None

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def __iter__(self):
        return iter(self.variables)

    def __len__(self) -> int:
        return len(self.variables)

    @property
    def names(self) -> tuple[str, ...]:
        """Variable names in declaration order."""
        return tuple(v.name for v in self.variables)

    @property
    def order(self) -> tuple[str, ...]:
        """Variable names in a topological order (parents before children)."""
        return self._order

    @property
    def cards(self) -> dict[str, int]:
        """Number of states of every variable (and of every lagged reference, ``<start>`` included)."""
        out = {v.name: v.card for v in self.variables}
        out.update((r, v.card) for r, v in self._lags.items())
        return out

    # -- time -----------------------------------------------------------------------------------
    @property
    def dynamic(self) -> bool:
        """Whether some variable has a lagged parent (the samples of a grasp form a Markov chain)."""
        return bool(self._lags)

    @property
    def lagged(self) -> tuple[str, ...]:
        """The lagged references in use (``"V[t-1]"``, ...), sorted."""
        return tuple(sorted(self._lags))

    def lags(self, name: str) -> tuple[str, ...]:
        """The lagged parents of ``name``, in declared order."""
        return tuple(p for p in self[name].parents if lag_source(p) is not None)

    def without_lags(self) -> "Network":
        """The same network with every lagged parent dropped (a dynamic network's static
        counterpart: ``eq1_dynamic().without_lags()`` is Eq. 1 under another name)."""
        return Network(tuple(Variable(v.name, v.states, v.plate,
                                      tuple(p for p in v.parents if lag_source(p) is None), v.doc)
                             for v in self.variables), name=self.name + "_without_lags")

    def lasting(self, names: Sequence[str], name: str | None = None) -> "Network":
        """The same network with each named sample-level variable's own previous value as its
        first parent (``X | X[t-1], ...``): a dynamic network whose levels of those variables
        can last over samples (their tables: :func:`hbm.tables.lift`). A variable that has its
        lag already keeps it.

        Raises:
            ValueError: a name that is not a sample-level variable of this network.
        """
        names = tuple(names)
        bad = [n for n in names if n not in self._index or self._index[n].plate != "sample"]
        if bad:
            raise ValueError(f"lasting: {bad} are not sample-level variables of network {self.name!r} "
                             f"({self.in_plate('sample')})")
        out = tuple(Variable(v.name, v.states, v.plate, (v.name + LAG,) + v.parents, v.doc)
                    if v.name in names and v.name + LAG not in v.parents else v for v in self.variables)
        return Network(out, name=name or f"{self.name}_lasting_{'_'.join(names)}")

    @property
    def lag_links(self) -> str:
        """The lagged parents for messages: ``"P[t-1] of P, V[t-1] of V"``."""
        return ", ".join(f"{p} of {v.name}" for v in self.variables for p in self.lags(v.name))

    def require_static(self, what: str) -> None:
        """Raise a ValueError saying that ``what`` does not take a dynamic network (yet)."""
        if self.dynamic:
            links = self.lag_links
            raise ValueError(f"{what}: network {self.name!r} is dynamic (lagged parents: {links}); "
                             f"{what} handles networks without lags only -- exact filtering "
                             f"(hbm.infer.filter, semantics='trial'), hbm.infer.predictive, counting and "
                             f"conjugate learning take dynamic networks")

    def unroll(self, n_samples: int) -> "Network":
        """The static network of one grasp of ``n_samples`` samples: trial-level variables once,
        each sample-level variable ``X`` as ``X_0 .. X_{n-1}``, a lagged parent ``X[t-1]`` of
        sample ``k`` becoming ``X_{k-1}`` (dropped at sample 0, whose tables are the ``<start>``
        rows; :func:`hbm.tables.unroll` slices the tables to match). For d-separation over time and
        for brute-force checks; it grows with ``n_samples``."""
        n_samples = int(n_samples)
        if n_samples < 1:
            raise ValueError(f"unroll: n_samples must be >= 1, got {n_samples}")
        trial = set(self.in_plate("trial"))
        names = {f"{v.name}_{k}" for v in self.variables if v.plate == "sample" for k in range(n_samples)}
        clash = sorted(names & trial)
        if clash:
            raise ValueError(f"unroll: unrolled name {clash[0]!r} is already a trial-level variable")

        def at(p, k):
            src = lag_source(p)
            if src is not None:
                return None if k == 0 else f"{src}_{k - 1}"
            return p if p in trial else f"{p}_{k}"

        out = [v for v in self.variables if v.plate == "trial"]
        for k in range(n_samples):
            for v in self.variables:
                if v.plate == "sample":
                    parents = tuple(q for q in (at(p, k) for p in v.parents) if q is not None)
                    out.append(Variable(f"{v.name}_{k}", v.states, "sample", parents, v.doc))
        return Network(tuple(out), name=f"{self.name}_unrolled_{n_samples}")

    def parents(self, name: str) -> tuple[str, ...]:
        return self[name].parents

    def children(self, name: str) -> tuple[str, ...]:
        """Variables with ``name`` as a parent, at the same sample or (a lag) at the next."""
        self[name]
        lagged = name + LAG
        return tuple(v.name for v in self.variables if name in v.parents or lagged in v.parents)

    def plate(self, name: str) -> str:
        return self[name].plate

    def states(self, name: str) -> tuple[str, ...]:
        return self[name].states

    def table_shape(self, name: str) -> tuple[int, ...]:
        """Shape of the conditional table of ``name``: parent cards in order, then its own."""
        v = self[name]
        return tuple(self[p].card for p in v.parents) + (v.card,)

    def n_parent_configs(self, name: str) -> int:
        """Number of rows of the table of ``name`` (product of parent cards; 1 for a root)."""
        n = 1
        for p in self[name].parents:
            n *= self[p].card
        return n

    def roots(self) -> tuple[str, ...]:
        return tuple(v.name for v in self.variables if not v.parents)

    def in_plate(self, plate: str) -> tuple[str, ...]:
        if plate not in PLATES:
            raise ValueError(f"plate must be one of {PLATES}, got {plate!r}")
        return tuple(v.name for v in self.variables if v.plate == plate)

    def ancestors(self, names: Iterable[str]) -> frozenset[str]:
        """The given variables and all their ancestors."""
        out: set[str] = set()
        stack = list(names)
        while stack:
            n = stack.pop()
            if n in out:
                continue
            src = lag_source(n)
            if src is not None:  # the previous sample's X has the same ancestors as X
                stack.append(src)
                continue
            out.add(self[n].name)
            stack.extend(self[n].parents)
        return frozenset(out)

    def code(self, name: str, label: str) -> int:
        """Integer code of state ``label`` of variable ``name``."""
        states = self[name].states
        try:
            return states.index(label)
        except ValueError:
            raise ValueError(f"variable {name!r}: unknown state {label!r}; states are {states}") from None

    # -- d-separation ---------------------------------------------------------------------------
    def d_separated(self, x: str, y: str, given: Iterable[str] = ()) -> bool:
        """Whether ``x`` and ``y`` are d-separated given ``given`` in this DAG (one sample of it;
        for a dynamic network see :meth:`unroll`).

        Reachability ("Bayes ball", Koller & Friedman Alg. 3.1): a trail is active when every
        collider on it is in, or has a descendant in, ``given`` and no other node on it is.
        """
        given = frozenset(given)
        for n in (x, y, *given):
            self[n]
        if x in given or y in given:
            return True
        return y not in self._reachable(x, given)

    def _reachable(self, source: str, given: frozenset[str]) -> set[str]:
        observed_or_ancestor = self.ancestors(given)
        children = {v.name: [] for v in self.variables}
        for v in self.variables:
            for p in v.parents:
                if lag_source(p) is None:
                    children[p].append(v.name)
        reached: set[str] = set()
        visited: set[tuple[str, str]] = set()
        stack = [(source, "up")]  # "up": arrived from a child; "down": arrived from a parent
        while stack:
            node, direction = stack.pop()
            if (node, direction) in visited:
                continue
            visited.add((node, direction))
            if node not in given:
                reached.add(node)
            parents = [p for p in self[node].parents if lag_source(p) is None]
            if direction == "up" and node not in given:
                stack.extend((p, "up") for p in parents)
                stack.extend((c, "down") for c in children[node])
            elif direction == "down":
                if node not in given:
                    stack.extend((c, "down") for c in children[node])
                if node in observed_or_ancestor:
                    stack.extend((p, "up") for p in parents)
        reached.discard(source)
        return reached

    def replace(self, name: str | None = None, **changes: Variable) -> "Network":
        """A new network with some variables replaced (by name) and optionally a new name."""
        unknown = set(changes) - set(self.names)
        if unknown:
            raise ValueError(f"replace: unknown variables {sorted(unknown)}")
        return Network(
            tuple(changes.get(v.name, v) for v in self.variables), name=name or self.name
        )

    def describe(self) -> str:
        """A readable listing of the factorisation, one conditional per line."""
        lines = [f"{self.name}: P(" + ", ".join(self.order) + ") ="]
        for n in self.order:
            v = self[n]
            cond = f"{n} | {', '.join(v.parents)}" if v.parents else n
            lines.append(f"  P({cond})   [{v.plate}; {', '.join(v.states)}]")
        if self.dynamic:
            lines.append(f"  (a lagged parent X{LAG} is X at the previous sample; {START} at a grasp's first)")
        return "\n".join(lines)


def _topological_order(variables: Sequence[Variable]) -> tuple[str, ...]:
    parents = {v.name: list(v.parents) for v in variables}
    order: list[str] = []
    state: dict[str, int] = {}  # 1 = on the stack, 2 = done

    def visit(n: str, path: tuple[str, ...]):
        if state.get(n) == 2:
            return
        if state.get(n) == 1:
            cycle = " -> ".join(path[path.index(n):] + (n,))
            raise ValueError(f"variable {n!r}: cycle {cycle}")
        state[n] = 1
        for p in parents[n]:
            if lag_source(p) is None:  # a lag crosses time: never a cycle
                visit(p, path + (n,))
        state[n] = 2
        order.append(n)

    for v in variables:
        visit(v.name, ())
    return tuple(order)


# ------------------------------------------------------------------------------------------------
# The paper's network and its variants, all from one builder.


def grasp_network(
    objects: Sequence[str] = ("mug", "rubik_cube"),
    tasks: Sequence[str] = ("pickup_place", "pickup_pour"),
    *,
    fingers: Sequence[str] = ("index",),
    force_velocity: bool = False,
    flexure_on_power: bool = False,
    persistent: Sequence[str] = (),
    name: str | None = None,
) -> Network:
    """The grasp-behaviour network of Eq. 1 and its variants.

    Args:
        objects, tasks: state labels of O and T.
        fingers: which fingers carry force and flexure variables. The index finger's variables
            are always named ``F1, F2, F3, X`` (as in the paper) so evidence for Eq. 1 also fits
            the variants; another finger ``f`` gets ``f_F1, f_F2[, f_F3]`` (one per Tekscan
            region of it, distal first) and ``f_X``.
        force_velocity: add the paper's force-velocity dependency (section 4.3): V also depends
            on the power level P (a strong grasp is slower to move with).
        flexure_on_power: flexure also depends on the power level P.
        persistent: sample-level variables whose previous value is their first parent
            (``P | P[t-1], B, S, O, T``): a dynamic network whose levels last over samples.
    """
    objects, tasks = tuple(objects), tuple(tasks)
    unknown = [f for f in fingers if f not in FINGER_REGIONS]
    if unknown:
        raise ValueError(f"unknown fingers {unknown}; known: {tuple(FINGER_REGIONS)}")
    if len(set(fingers)) != len(fingers):
        raise ValueError(f"repeated finger in {tuple(fingers)}")
    variables = [
        Variable("B", BEHAVIOURS, "trial", (), "grasp behaviour"),
        Variable("S", ("failure", "success"), "trial", ("B",), "success of the task"),
        Variable("O", objects, "trial", ("B",), "object grasped"),
        Variable("T", tasks, "trial", ("B", "O"), "task context"),
        Variable("P", ("light", "strong"), "sample", ("B", "S", "O", "T"), "power level applied"),
    ]
    flex_parents = ("O", "T", "P") if flexure_on_power else ("O", "T")
    for finger in fingers:
        n_regions = len(FINGER_REGIONS[finger])
        prefix = "" if finger == "index" else f"{finger}_"
        for r, region in enumerate(FINGER_REGIONS[finger]):
            variables.append(
                Variable(f"{prefix}F{r + 1}", LEVELS, "sample", ("P",),
                         f"force level, {finger} {region} region ({r + 1} of {n_regions})")
            )
        variables.append(Variable(f"{prefix}X", LEVELS, "sample", flex_parents,
                                  f"flexure level, {finger}"))
    v_parents = ("S", "O", "T", "P") if force_velocity else ("S", "O", "T")
    variables.append(Variable("V", ("slow", "fast"), "sample", v_parents, "hand velocity"))
    persistent = tuple(persistent)
    sample_names = [v.name for v in variables if v.plate == "sample"]
    unknown = [p for p in persistent if p not in sample_names]
    if unknown:
        raise ValueError(f"persistent: {unknown} are not sample-level variables of this network ({sample_names})")
    variables = [Variable(v.name, v.states, v.plate, (v.name + LAG,) + v.parents, v.doc)
                 if v.name in persistent else v for v in variables]
    if name is None:
        name = "eq1"
        if tuple(fingers) != ("index",):
            name += "_" + "_".join(fingers)
        if force_velocity:
            name += "_force_velocity"
        if flexure_on_power:
            name += "_flexure_on_power"
        if persistent:
            name += "_dynamic" if set(persistent) == {"P", "V"} else "_persistent_" + "_".join(persistent)
    return Network(tuple(variables), name=name)


def eq1(objects: Sequence[str] = ("mug", "rubik_cube"),
        tasks: Sequence[str] = ("pickup_place", "pickup_pour")) -> Network:
    """The paper's network (Eq. 1): index finger only.

    P(B) P(S|B) P(O|B) P(T|B,O) P(P|B,S,O,T) P(F1|P) P(F2|P) P(F3|P) P(X|O,T) P(V|S,O,T).
    """
    return grasp_network(objects, tasks)


def eq1_dynamic(objects: Sequence[str] = ("mug", "rubik_cube"),
                tasks: Sequence[str] = ("pickup_place", "pickup_pour")) -> Network:
    """Eq. 1 with persistent power and velocity levels, a two-slice dynamic network:
    ``P | P[t-1], B, S, O, T`` and ``V | V[t-1], S, O, T``; the rest as in :func:`eq1`. The first
    sample's rows are those at ``P[t-1] = <start>`` and ``V[t-1] = <start>``."""
    return grasp_network(objects, tasks, persistent=("P", "V"))


def force_velocity(objects: Sequence[str] = ("mug", "rubik_cube"),
                   tasks: Sequence[str] = ("pickup_place", "pickup_pour")) -> Network:
    """Eq. 1 with the force-velocity dependency the paper discusses: V | S, O, T, P."""
    return grasp_network(objects, tasks, force_velocity=True)


def five_fingers(objects: Sequence[str] = ("mug", "rubik_cube"),
                 tasks: Sequence[str] = ("pickup_place", "pickup_pour")) -> Network:
    """Eq. 1 extended to all five fingers: each finger its own force regions and flexure."""
    return grasp_network(objects, tasks, fingers=tuple(FINGER_REGIONS))


# ------------------------------------------------------------------------------------------------
# Baseline structures derived from any network (the comparisons of issue 11).


def naive_bayes(network: Network, target: str, drop: Sequence[str] = ()) -> Network:
    """Naive Bayes over ``network``'s variables: ``target`` (trial-level) the only parent of
    every other variable not in ``drop`` (e.g. a latent one), plates and states kept."""
    _check_target(network, target, drop)
    keep = [v for v in network.variables if v.name not in drop]
    out = [Variable(v.name, v.states, v.plate, () if v.name == target else (target,), v.doc) for v in keep]
    return Network(tuple(out), name=f"{network.name}_naive_bayes")


def class_hmm(network: Network, target: str, drop: Sequence[str] = (), hidden_states: int = 3,
              hidden: str = "H") -> Network:
    """One hidden Markov model per class of ``target``: a latent sample-level chain ``hidden``
    (``hidden | hidden[t-1], target``) and every observed sample-level variable (not in
    ``drop``) depending on ``hidden`` and ``target``; other trial-level variables depend on
    ``target`` alone. Learn it with :func:`hbm.fit.em` (``latent=(hidden,)``)."""
    _check_target(network, target, drop)
    if hidden in network and hidden not in drop:
        raise ValueError(f"class_hmm: hidden variable name {hidden!r} is taken in network {network.name!r}")
    if hidden_states < 2:
        raise ValueError(f"class_hmm: needs at least 2 hidden states, got {hidden_states}")
    out = [Variable(target, network[target].states, "trial", (), network[target].doc)]
    out += [Variable(v.name, v.states, "trial", (target,), v.doc) for v in network.variables
            if v.plate == "trial" and v.name != target and v.name not in drop]
    out.append(Variable(hidden, tuple(f"h{k}" for k in range(hidden_states)), "sample", (hidden + LAG, target),
                        "hidden state of the class's Markov chain"))
    out += [Variable(v.name, v.states, "sample", (hidden, target), v.doc) for v in network.variables
            if v.plate == "sample" and v.name not in drop]
    return Network(tuple(out), name=f"{network.name}_class_hmm")


def _check_target(network: Network, target: str, drop: Sequence[str]) -> None:
    if target not in network or network.plate(target) != "trial":
        raise ValueError(f"target {target!r} is not a trial-level variable of network {network.name!r}")
    unknown = [d for d in drop if d not in network]
    if unknown or target in drop:
        raise ValueError(f"drop: {unknown or [target]} cannot be dropped from network {network.name!r}")


def from_spec(spec: Mapping[str, Mapping], name: str = "network") -> Network:
    """Build a network from plain data, e.g. parsed JSON.

    ``spec`` maps each variable name to ``{"states": [...], "plate": "trial"|"sample",
    "parents": [...]}`` (``parents`` optional); declaration order is the mapping's order.
    """
    variables = []
    for vname, entry in spec.items():
        missing = {"states", "plate"} - set(entry)
        if missing:
            raise ValueError(f"variable {vname!r}: spec lacks {sorted(missing)}")
        variables.append(Variable(vname, tuple(entry["states"]), entry["plate"],
                                  tuple(entry.get("parents", ())), entry.get("doc", "")))
    return Network(tuple(variables), name=name)


def to_spec(network: Network) -> dict:
    """The inverse of :func:`from_spec`: plain, JSON-serialisable data."""
    return {
        v.name: {"states": list(v.states), "plate": v.plate, "parents": list(v.parents),
                 "doc": v.doc}
        for v in network.variables
    }
