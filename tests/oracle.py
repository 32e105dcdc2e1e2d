"""Brute-force references: plain Python loops over every joint configuration (float64).

Deliberately naive and independent of hbm.infer: no factor gathering, no elimination order,
no log space -- just the definition of the joint and of conditioning.
"""

from __future__ import annotations

import itertools

import numpy as np


def joint_prob(network, tables, assignment, skip=(), replace=None):
    """Product of every table's entry at ``assignment`` (dict name -> code).

    ``skip``: variables whose tables are left out; ``replace``: ``(names, joint array)`` used
    instead of those roots' tables.
    """
    p = 1.0
    if replace is not None:
        names, joint = replace
        p *= float(joint[tuple(assignment[n] for n in names)])
        skip = tuple(skip) + tuple(names)
    for v in network.variables:
        if v.name in skip:
            continue
        idx = tuple(assignment[n] for n in v.parents + (v.name,))
        p *= float(np.asarray(tables[v.name], dtype=np.float64)[idx])
    return p


def configurations(network, names):
    for combo in itertools.product(*(range(network[n].card) for n in names)):
        yield dict(zip(names, combo))


def posterior(network, tables, evidence_row, query, replace=None):
    """P(query | evidence) for one evidence row (dict name -> int), shape (|q1|, ...)."""
    out = np.zeros([network[q].card for q in query])
    for a in configurations(network, network.names):
        if any(a[n] != v for n, v in evidence_row.items()):
            continue
        out[tuple(a[q] for q in query)] += joint_prob(network, tables, a, replace=replace)
    return out / out.sum()


def filter_trial(network, tables, trial_ev, sample_ev, query, mask=None, evidence=False):
    """Plate semantics for one trial: answers after each sample, shape (time, |q|...).

    ``trial_ev``: name -> int; ``sample_ev``: name -> 1-D int array over time. With
    ``evidence``, also ``P(trial evidence, samples 1..t)`` after each sample, shape (time,).
    """
    trial_vars = network.in_plate("trial")
    sample_vars = network.in_plate("sample")
    n_t = len(next(iter(sample_ev.values())))
    mask = np.ones(n_t, bool) if mask is None else np.asarray(mask)
    configs = [z for z in configurations(network, trial_vars)
               if all(z[n] == v for n, v in trial_ev.items())]
    weight = np.array([joint_prob(network, tables, z, skip=sample_vars) for z in configs])
    answers, marginal = [], []
    for t in range(n_t):
        if mask[t]:
            lik = np.zeros(len(configs))
            for i, z in enumerate(configs):
                for s in configurations(network, sample_vars):
                    if any(s[n] != sample_ev[n][t] for n in sample_ev):
                        continue
                    lik[i] += joint_prob(network, tables, {**z, **s}, skip=trial_vars)
            weight = weight * lik
        out = np.zeros([network[q].card for q in query])
        for w, z in zip(weight, configs):
            out[tuple(z[q] for q in query)] += w
        answers.append(out / out.sum())
        marginal.append(weight.sum())
    if evidence:
        return np.stack(answers), np.array(marginal)
    return np.stack(answers)


def _evidence_prob(network, tables, row, replace=None):
    """P(row) for one evidence row, every other variable summed out."""
    return sum(joint_prob(network, tables, a, replace=replace) for a in configurations(network, network.names)
               if all(a[n] == v for n, v in row.items()))


def filter_paper(network, tables, trial_ev, sample_ev, query, carry, mask=None, evidence=False):
    """The paper's recursion for one trial, each sample a full instance of the network. With
    ``evidence``, also the paper model's ``log P(e_1..t)`` after each sample: the sum over valid
    samples of ``log P(e_s)`` with the carried variables' prior being their posterior so far."""
    n_t = len(next(iter(sample_ev.values())))
    log_z, evid = 0.0, []
    mask = np.ones(n_t, bool) if mask is None else np.asarray(mask)
    carry = tuple(c for c in carry if c not in trial_ev)
    prior = None
    if carry:
        joint = np.ones([network[c].card for c in carry])
        for i, c in enumerate(carry):
            shape = [1] * len(carry)
            shape[i] = network[c].card
            joint = joint * np.asarray(tables[c], dtype=np.float64).reshape(shape)
        prior = (carry, joint)
    answers, last = [], None
    for t in range(n_t):
        if not mask[t]:
            if last is None:
                last = posterior(network, tables, dict(trial_ev), query, replace=prior)
            answers.append(last)
            evid.append(log_z)
            continue
        row = dict(trial_ev)
        row.update({n: int(v[t]) for n, v in sample_ev.items()})
        last = posterior(network, tables, row, query, replace=prior)
        answers.append(last)
        if evidence:
            log_z += np.log(_evidence_prob(network, tables, row, replace=prior))
            evid.append(log_z)
        if carry:
            prior = (carry, posterior(network, tables, row, carry, replace=prior))
    if evidence:
        return np.stack(answers), np.array(evid)
    return np.stack(answers)


def log_evidence_trial(network, tables, trial_ev, sample_ev):
    """``log P(trial evidence, samples 1..t)`` after each sample, float64, for long grasps.

    The same definition as :func:`filter_trial` with ``evidence=True``, but each distinct
    combination of sample evidence is enumerated once and the per-sample logs are added with
    ``np.cumsum`` in float64, so 10^6 samples take a fraction of a second.
    """
    trial_vars = network.in_plate("trial")
    sample_vars = network.in_plate("sample")
    obs = sorted(sample_ev)
    free = [n for n in sample_vars if n not in obs]
    combos, inv = np.unique(np.stack([np.asarray(sample_ev[n]) for n in obs], 1), axis=0, return_inverse=True)
    configs = [z for z in configurations(network, trial_vars) if all(z[n] == v for n, v in trial_ev.items())]
    log_prior = np.log([joint_prob(network, tables, z, skip=sample_vars) for z in configs])
    log_lik = np.zeros((len(configs), len(combos)))
    for i, z in enumerate(configs):
        for j, c in enumerate(combos):
            a = {**z, **{n: int(v) for n, v in zip(obs, c)}}
            log_lik[i, j] = np.log(sum(joint_prob(network, tables, {**a, **f}, skip=trial_vars)
                                       for f in configurations(network, free)))
    cum = log_prior[:, None] + np.cumsum(log_lik[:, inv.ravel()], axis=1)
    top = cum.max(0)
    return top + np.log(np.exp(cum - top).sum(0))


def dirichlet_trial(network, components, trial_ev, sample_ev, query, mask=None, gaps=False):
    """Answers after each sample of one trial when every table row is Dirichlet: the exact
    posterior predictive ``P(query | evidence so far)``, every row integrated analytically.

    ``components``: a list of ``{name: concentration}`` (an equal-weight mixture). Every joint
    state of the unobserved trial variables and every sequence of the unobserved sample variables
    of ``sample_ev``'s variables' network is enumerated; each table row's counts give its
    Dirichlet-multinomial factor ``B(a + n) / B(a)``. Variables in neither ``trial_ev`` nor
    ``sample_ev`` are latent (barren ones too: their factors integrate to one anyway). Returns
    ``(time, |q1|, ...)``. Of a dynamic network, a lagged parent is read at the previous valid
    sample (``<start>`` at the first): exact when the mask only cuts the grasp's end. With
    ``gaps``, a masked sample is a sample whose every variable is unobserved instead (enumerated
    too): the exact answer of a dynamic network whose mask has gaps; the answer at a masked
    sample is the one after the last valid sample before it.
    """
    from math import lgamma

    from hbm.networks import lag_source

    trial_vars = network.in_plate("trial")
    sample_vars = network.in_plate("sample")
    n_t = len(next(iter(sample_ev.values())))
    mask = np.ones(n_t, bool) if mask is None else np.asarray(mask)
    hidden_t = [n for n in trial_vars if n not in trial_ev]
    latent = [n for n in sample_vars if n not in sample_ev]
    out = np.zeros((n_t,) + tuple(network[q].card for q in query))

    def log_b(a):
        return sum(lgamma(x) for x in a) - lgamma(sum(a))

    for t in range(n_t):
        if gaps:
            seen = [s for s in range(t + 1) if mask[s]]
            valid = list(range(seen[-1] + 1)) if seen else []
        else:
            valid = [s for s in range(t + 1) if mask[s]]
        hid = [latent if mask[s] else list(sample_vars) for s in valid]  # unobserved at each sample
        num = np.zeros(out.shape[1:])
        for h in configurations(network, hidden_t):
            a_t = dict(trial_ev, **h)
            for seq in itertools.product(*(range(network[z].card) for i in range(len(valid)) for z in hid[i])):
                it = iter(seq)
                per_sample = []
                for i in range(len(valid)):
                    per_sample.append({z: next(it) for z in hid[i]})
                # counts of every table cell over this trial
                counts = {v.name: {} for v in network.variables}
                at = [dict(a_t, **{n: int(sample_ev[n][s]) for n in sample_ev if mask[s]}, **per_sample[i])
                      for i, s in enumerate(valid)]
                for v in network.variables:
                    for i, r in enumerate([a_t] if v.plate == "trial" else at):
                        # a lagged parent: its variable at the previous valid sample, <start> first
                        pa = tuple((network[lag_source(p)].card if i == 0 else at[i - 1][lag_source(p)])
                                   if lag_source(p) else r[p] for p in v.parents)
                        c = counts[v.name].setdefault(pa, np.zeros(v.card))
                        c[r[v.name]] += 1
                total = 0.0
                for comp in components:
                    lp = 0.0
                    for name, rows in counts.items():
                        a = np.asarray(comp[name], np.float64)
                        for pa, c in rows.items():
                            lp += log_b(a[pa] + c) - log_b(a[pa])
                    total += np.exp(lp) / len(components)
                num[tuple(h.get(q, trial_ev.get(q)) for q in query)] += total
        out[t] = num / num.sum()
    return out


def filter_dynamic(network, tables, trial_ev, sample_ev, query, mask=None, evidence=False):
    """A dynamic network's answers for one trial by enumerating whole sequences (float64).

    After sample ``t``: sum over every trial-level configuration and every value of every
    sample-level variable at samples ``0..t`` of the product of all tables (a lagged parent read
    at the previous sample, ``<start>`` -- code ``card`` -- at the first), restricted to the
    evidence at valid samples. Exponential in ``t``: for a few samples of tiny networks only.
    """
    trial_vars = network.in_plate("trial")
    sample_vars = network.in_plate("sample")
    n_t = len(next(iter(sample_ev.values())))
    mask = np.ones(n_t, bool) if mask is None else np.asarray(mask)
    t64 = {n: np.asarray(tables[n], dtype=np.float64) for n in network.names}
    answers, marginal = [], []
    for t in range(n_t):
        out = np.zeros([network[q].card for q in query])
        for z in configurations(network, trial_vars):
            if any(z[n] != v for n, v in trial_ev.items()):
                continue
            pz = np.prod([t64[n][tuple(z[x] for x in network[n].parents + (n,))] for n in trial_vars])
            for seq in itertools.product(*(range(network[n].card) for n in sample_vars for _ in range(t + 1))):
                at = {(n, k): seq[i * (t + 1) + k] for i, n in enumerate(sample_vars) for k in range(t + 1)}
                if any(mask[k] and at[(n, k)] != int(sample_ev[n][k]) for n in sample_ev for k in range(t + 1)):
                    continue
                p = pz
                for k in range(t + 1):
                    for n in sample_vars:
                        p *= t64[n][_parents_at(network, n, k, z, at) + (at[(n, k)],)]
                out[tuple(z[q] for q in query)] += p
        marginal.append(out.sum())
        answers.append(out / out.sum())
    if evidence:
        return np.stack(answers), np.array(marginal)
    return np.stack(answers)


def _parents_at(network, name, k, trial, at):
    """The parent states of ``name`` at sample ``k``: trial-level ones from ``trial``, the
    others from ``at[(variable, sample)]``, a lagged parent at sample ``k - 1`` (``<start>``,
    code ``card``, at the first)."""
    from hbm.networks import lag_source

    idx = []
    for x in network[name].parents:
        src = lag_source(x)
        if src is not None:
            idx.append(network[src].card if k == 0 else at[(src, k - 1)])
        else:
            idx.append(trial[x] if x in trial else at[(x, k)])
    return tuple(idx)


def expected_counts_dynamic(network, tables, trial_values, sample_values, latent):
    """Posterior expected counts of every table for one trial of a dynamic network, by
    enumerating every sequence of the (sample-level) ``latent`` variables (float64).

    ``trial_values``: name -> int for every trial-level variable; ``sample_values``: name -> 1-D
    int array over time for every observed sample-level variable. Returns ``(counts, P(data))``.
    """
    t64 = {n: np.asarray(tables[n], dtype=np.float64) for n in network.names}
    n_t = len(next(iter(sample_values.values())))
    sample_vars = network.in_plate("sample")
    total = {n: np.zeros(network.table_shape(n)) for n in network.names}
    evidence = 0.0
    for seq in itertools.product(*(range(network[n].card) for n in latent for _ in range(n_t))):
        at = {(n, k): int(sample_values[n][k]) for n in sample_values for k in range(n_t)}
        at.update({(n, k): seq[i * n_t + k] for i, n in enumerate(latent) for k in range(n_t)})
        entries = []
        for n in network.in_plate("trial"):
            entries.append((n, tuple(trial_values[x] for x in network[n].parents + (n,))))
        for k in range(n_t):
            for n in sample_vars:
                entries.append((n, _parents_at(network, n, k, trial_values, at) + (at[(n, k)],)))
        p = float(np.prod([t64[n][i] for n, i in entries]))
        evidence += p
        for n, i in entries:
            total[n][i] += p
    return {n: c / evidence for n, c in total.items()}, evidence
