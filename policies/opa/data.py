"""Synthetic pre-training data: generation (multi-process, deterministic per seed), on-disk format, loading.

On-disk format of a data set directory (one per dim x kind)::

    DIR/meta.json   {"format": 2, "dim", "kind", "n", "seed", "step", "test_fraction",
                     "agent_radius", "goal_radius", "units_per_metre", "n_train", "n_test", ...}
    DIR/train.npz   one row per expert step (below); DIR/test.npz the same for held-out trajectories

kind "pos" arrays (nodes = [object A, object B, goal]; node_type 0 repel, 1 attract, 2 goal, 3 strong attract, 4 none,
5 far attract):
    agent (M, d), goal (M, d), nodes_p (M, 3, d), nodes_r (M, 3), node_type (M, 3) int64,
    node_mix_type (M, 3) int64 and node_mix (M, 3) float: a node's features are
    (1 - node_mix) * table[node_type] + node_mix * table[node_mix_type] (a long-range object whose
    shell lies between strong and far attract's; node_mix 0 for every other node),
    node_passed (M, 3) float: the pass memory of every node (size-relative distance now minus the
    least one along the path so far, 0 for the goal; `OPAPolicy.pass_memory`),
    label (M, d) unit direction of the expert's next step, traj (M,) trajectory index. Each
    trajectory holds its expert steps followed by as many corrective samples (states displaced off
    the path, labelled back toward it; see `synthetic.corrective_samples`).
kind "rot" arrays (nodes = [object, start, goal]; node_type 0 ignore / 1 care, 2 start, 3 goal,
4 far care): agent, goal, nodes_p, nodes_r, node_type, traj as above; node_mix_type / node_mix as
for pos (a care object's blend toward far care, 1 for far care itself); nodes_rot (M, 3) angles (2-D) or
    (M, 3, 3, 3) rotation matrices (3-D); label (M, 2 | 6) desired orientation at the next step;
    changing (M,) bool: the step is under a care object's influence (used to balance batches).

Trajectory i of seed S is drawn from ``np.random.default_rng([S, i])``, so the data do not depend on
the number of worker processes. Trajectories are split into train/test by a permutation of seed S.

Scale-out (`opa data generate --backend ray`): the trajectories are cut into shards of `SHARD`
consecutive indices (`shards`); a shard's seeds are those of its trajectories, ``[S, i]`` for i in
the shard, so neither the shard size nor where a shard runs changes a byte of the arrays, and the
data set of a Ray run is the one of a local run with any --workers.
"""
from __future__ import annotations

import json
import time
import multiprocessing as mp
from functools import partial
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

import numpy as np

from policies.opa import synthetic as syn
from policies.opa.node_types import POS_TYPES, ROT_TYPES
from policies.opa.paths import default_data_dir  # noqa: F401 (part of this module's API)
from policies.units import DEFAULT_AGENT_RADIUS, DEFAULT_GOAL_RADIUS, UNITS_PER_METRE

# 2: strong-attract and none objects (node_type 3, 4), task-scale radii; 3: + far attract (5), long
# range; 4: + long-range objects with a shell between the two (node_mix_type, node_mix); 5: + long-range
# objects beside the start or beyond the goal, and every node's pass memory (node_passed); 6: rotation
# far care objects and care - far care blends (rot node_mix_type, node_mix)
DATA_FORMAT = 6
KINDS = ("pos", "rot")
# pos: 5 kinds x task-scale radii x objects beyond the ends; with the pass memory 12 000 scenes
# (and 24 epochs) imitate the long-range shells better than 3000 (12 epochs): issue 11, seventh round
DEFAULT_N = {"pos": 12000, "rot": 3000}
DEFAULT_SEED = {"pos": 1, "rot": 2}
TEST_FRACTION = 0.1


def _check(dim: int, kind: str) -> None:
    if dim not in (2, 3):
        raise ValueError(f"--dim must be 2 or 3, got {dim!r}")
    if kind not in KINDS:
        raise ValueError(f"--kind must be one of {KINDS}, got {kind!r}")


POS_KINDS = ("repel", "attract", "strong_attract", "none", "far_attract")
POS_TYPE_ID = {k: POS_TYPES.index(k) for k in POS_KINDS}  # rows of the policy's type table
# Objects of the pre-training scenes: the tasks' radii (log-uniform 3 cm .. 0.5 m), start and goal
# outside every reach, lines that cross the reach or pass up to 2.5 reaches off (outside the reach of
# attract, repel and none - "beyond it, no effect" - inside the pull of the long-range kinds).
OBJECT_KW = dict(radius_range=syn.TRAIN_RADIUS_RANGE, log_radius=True, ends_clear=True, max_lateral=2.5)
# The rotation scenes' one object: care's weight is 0 beyond 1.4 reaches, so farther objects only
# dilute the care examples.
ROT_MAX_LATERAL = 1.6
# A care object is care, far care or a blend of the two (mix uniform), a third each; the object stands
# up to ROT_MAX_LATERAL reaches off the line plus how much farther its blend reaches, so every blend is
# seen beyond where it stops turning (an ignore object draws a mix too, for the same distances).
ROT_CARE_MIX_WEIGHTS = (1 / 3, 1 / 3, 1 / 3)  # care, far care, blend
ROT_TYPE_ID = {k: i for i, k in enumerate(ROT_TYPES)}  # rows of the policy's rotation type table
# Share of long-range objects whose shell is drawn uniformly between strong and far attract's, their
# features the same blend of the two types' (MIXED_SHELL_FRACTION). With the two shells alone the
# network learned no continuum: a c_P between the two types switched from one shell to the other
# within 0.15 of its span (CanInspection: passes 0.37 m at -0.85, 0.14 m at -1.0), so the c_P that
# one correction fits passes a new scene anywhere in that range.
MIXED_SHELL_FRACTION = 0.5
# Share of the scenes with a long-range object whose first kind is moved beside the start or beyond
# the goal (BEYOND_END_ALONG, as a fraction of start->goal; up to BEYOND_END_LATERAL reaches off the
# line): the tasks' new scenes put the preference object there (CanInspection's inspector at
# -0.12..1.09 of the carry, further with the reach), and the expert then swings out and comes back.
BEYOND_END_FRACTION = 0.4
BEYOND_END_ALONG = ((1.15, 1.8), (-0.8, -0.15))
BEYOND_END_LATERAL = 2.0


def position_trajectory(dim: int, seed: int, index: int, step: float = syn.DEFAULT_STEP) -> Dict[str, np.ndarray]:
    """One elastic-band expert trajectory with two objects of two different kinds among repel,
    attract, strong attract, far attract and none (the expert ignores it: the neutral type new
    objects start at)."""
    rng = np.random.default_rng([seed, index])
    start, goal = syn.sample_start_goal(rng, dim, syn.TRAIN_START_GOAL_DISTANCE_RANGE)
    kinds = [str(k) for k in rng.choice(POS_KINDS, size=2, replace=False)]
    (pa, ra), (pb, rb) = syn.sample_two_objects(rng, start, goal, **OBJECT_KW)
    placed = [(pa, ra), (pb, rb)]
    long_range = [j for j, k in enumerate(kinds) if k in syn.LONG_RANGE_KINDS]
    if long_range and rng.random() < BEYOND_END_FRACTION:
        j = long_range[0]
        along = BEYOND_END_ALONG[int(rng.random() < 0.5)]
        moved = syn.sample_object_near_path(rng, start, goal, along=along, **{**OBJECT_KW, "max_lateral": BEYOND_END_LATERAL})
        if syn.reaches_apart(moved, placed[1 - j]):
            placed[j] = moved
    (pa, ra), (pb, rb) = placed
    near, far = (syn.ATTRACT_SHELL[k] for k in syn.LONG_RANGE_KINDS)
    mix = [float(rng.uniform()) if k in syn.LONG_RANGE_KINDS and rng.random() < MIXED_SHELL_FRACTION else None
           for k in kinds]
    objs = [syn.BandObject(p, r, k, None if m is None else near + m * (far - near))
            for p, r, k, m in zip((pa, pb), (ra, rb), kinds, mix)]
    path = syn.elastic_band(start, goal, objs, step=step, shells=True)
    states, nxt = path[:-1], path[1:]
    d = nxt - states
    label = d / np.linalg.norm(d, axis=1, keepdims=True)
    # Corrective copies (DART-style): states knocked off the path, labelled back toward it, so
    # rollouts that drift off the expert's path (e.g. into a repel object's reach) know the way out.
    noisy, noisy_label = syn.corrective_samples(rng, path, objs)
    obj_p, reach = np.stack([pa, pb]), np.array([ra, rb]) + DEFAULT_AGENT_RADIUS
    srd_path = np.linalg.norm(states[:, None] - obj_p[None], axis=-1) / reach
    least = np.minimum.accumulate(srd_path, axis=0)
    # a displaced copy of state k has the path's memory before k plus its own distance
    before = np.vstack([srd_path[:1], least[:-1]])
    srd_noisy = np.linalg.norm(noisy[:, None] - obj_p[None], axis=-1) / reach
    passed = np.concatenate([srd_path - least, srd_noisy - np.minimum(before, srd_noisy)])
    passed = np.concatenate([passed, np.zeros((len(passed), 1))], axis=1)  # the goal: never "passed"
    states = np.concatenate([states, noisy])
    label = np.concatenate([label, noisy_label])
    T = len(states)
    # a blended object is node_mix of the way from strong to far attract; any other is its own type
    blend = [(k, k, 0.0) if m is None else (*syn.LONG_RANGE_KINDS, m) for k, m in zip(kinds, mix)]
    goal_id = POS_TYPES.index("goal")
    types = np.array([POS_TYPE_ID[a] for a, _, _ in blend] + [goal_id])
    mix_types = np.array([POS_TYPE_ID[b] for _, b, _ in blend] + [goal_id])
    weights = np.array([w for _, _, w in blend] + [0.0])
    return {
        "agent": states, "goal": np.tile(goal, (T, 1)),
        "nodes_p": np.tile(np.stack([pa, pb, goal])[None], (T, 1, 1)),
        "nodes_r": np.tile(np.array([ra, rb, DEFAULT_GOAL_RADIUS])[None], (T, 1)),
        "node_type": np.tile(types[None], (T, 1)), "node_mix_type": np.tile(mix_types[None], (T, 1)),
        "node_mix": np.tile(weights[None], (T, 1)), "node_passed": passed, "label": label,
    }


def rotation_trajectory(dim: int, seed: int, index: int, step: float = syn.DEFAULT_STEP) -> Dict[str, np.ndarray]:
    """One rotation expert trajectory: one ignore or care object (care, far care or a blend of the
    two), start/goal orientation matching."""
    rng = np.random.default_rng([seed, index])
    start, goal = syn.sample_start_goal(rng, dim, syn.TRAIN_START_GOAL_DISTANCE_RANGE)
    kind = int(rng.choice(3, p=ROT_CARE_MIX_WEIGHTS))
    mix = (0.0, 1.0, float(rng.uniform()))[kind]
    max_lateral = ROT_MAX_LATERAL + mix * (syn.FAR_CARE_ZERO - syn.CARE_ZERO)
    po, ro = syn.sample_object_near_path(rng, start, goal, **{**OBJECT_KW, "max_lateral": max_lateral})
    # The path near the object is shaped by any position kind (or none), so the network sees all the
    # distances at which the eval and the tasks pass objects.
    path_kind = POS_KINDS[int(rng.integers(len(POS_KINDS)))]
    path = syn.elastic_band(start, goal, [syn.BandObject(po, ro, path_kind)], step=step, shells=True)
    care = bool(rng.random() < 0.5)
    rs = syn.random_orientation(rng, dim)
    rg = syn.perturb_orientation(rng, rs, dim)
    robj = syn.random_orientation(rng, dim)
    target = syn.encode_orientation(syn.apply_offset(robj, syn.true_care_offset(dim), dim), dim) if care else None
    labels, w = syn.rotation_expert(path[1:], start, goal, syn.encode_orientation(rs, dim),
                                    syn.encode_orientation(rg, dim), po, ro, target, care_mix=mix)
    states = path[:-1]
    T = len(states)
    ends = (ROT_TYPE_ID["start"], ROT_TYPE_ID["goal"])
    if dim == 2:
        rots = np.tile(np.array([robj, rs, rg])[None], (T, 1))
    else:
        rots = np.tile(np.stack([robj.as_matrix(), rs.as_matrix(), rg.as_matrix()])[None], (T, 1, 1, 1))
    return {
        "agent": states, "goal": np.tile(goal, (T, 1)),
        "nodes_p": np.tile(np.stack([po, start, goal])[None], (T, 1, 1)),
        "nodes_r": np.tile(np.array([ro, DEFAULT_GOAL_RADIUS, DEFAULT_GOAL_RADIUS])[None], (T, 1)),
        "node_type": np.tile(np.array([ROT_TYPE_ID["care" if care else "ignore"], *ends])[None], (T, 1)),
        "node_mix_type": np.tile(np.array([ROT_TYPE_ID["far_care" if care else "ignore"], *ends])[None], (T, 1)),
        "node_mix": np.tile(np.array([mix if care else 0.0, 0.0, 0.0])[None], (T, 1)),
        "nodes_rot": rots, "label": labels, "changing": w > 0.01,
    }


def _one(index: int, dim: int, kind: str, seed: int, step: float) -> Dict[str, np.ndarray]:
    fn = position_trajectory if kind == "pos" else rotation_trajectory
    return fn(dim, seed, index, step)


SHARD = 64  # trajectories per shard of a distributed run (one Ray task: ~ seconds of work)


def shards(n: int, size: int = SHARD) -> List[range]:
    """Consecutive index ranges covering range(n), each at most `size` long."""
    return [range(a, min(n, a + size)) for a in range(0, n, size)]


def _shard(spec: Dict[str, Any], indices: range) -> List[Dict[str, np.ndarray]]:
    """The trajectories of one shard (`spec`: dim, kind, seed, step), in index order."""
    return [_one(i, **spec) for i in indices]


def _stack(trajs: List[Dict[str, np.ndarray]], ids: np.ndarray) -> Dict[str, np.ndarray]:
    out = {k: np.concatenate([trajs[i][k] for i in ids]) for k in trajs[0]}
    out["traj"] = np.concatenate([np.full(len(trajs[i]["agent"]), i, dtype=np.int32) for i in ids])
    for k, v in out.items():
        if v.dtype == np.float64:
            out[k] = v.astype(np.float32)
    for k in ("node_type", "node_mix_type"):
        if k in out:
            out[k] = out[k].astype(np.int64)
    return out


def _worker_signals() -> None:
    """Pool workers leave SIGINT to the parent (a terminal's Ctrl-C reaches the whole process group;
    the parent then terminates them) and die quietly on the pool's SIGTERM."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def generate(dim: int, kind: str, n: int, seed: int, out: Union[str, Path], workers: int = 2,
             step: float = syn.DEFAULT_STEP, progress: bool = True, backend: Any = None) -> Dict:
    """Generate `n` expert trajectories into directory `out`; returns the meta dict.

    backend: None: `workers` local processes; else a connected scale-out backend (the application
    layer's `opa.backends.RayBackend`: anything with `map_unordered(fn, shared, items)` yielding
    `(item, result)` as each finishes) that runs the `shards`. Same arrays either way."""
    _check(dim, kind)
    if n < 2:
        raise ValueError(f"--n must be >= 2 (at least one train and one test trajectory), got {n}")
    from tqdm import tqdm

    t0 = time.perf_counter()
    job = partial(_one, dim=dim, kind=kind, seed=seed, step=step)
    bar = tqdm(total=n, desc=f"data {dim}d {kind}", disable=not progress, unit="traj")
    trajs: List[Dict[str, np.ndarray]] = []
    if backend is not None:
        from contextlib import closing

        trajs = [None] * n  # type: ignore[list-item]
        spec = dict(dim=dim, kind=kind, seed=seed, step=step)
        with closing(backend.map_unordered(_shard, spec, shards(n))) as finished:
            for indices, shard in finished:
                for i, t in zip(indices, shard):
                    if trajs[i] is not None:  # a retried shard must not be counted twice
                        raise RuntimeError(f"trajectory {i} arrived twice")
                    trajs[i] = t
                bar.update(len(indices))
    elif workers > 1:
        with mp.get_context("fork").Pool(workers, initializer=_worker_signals) as pool:
            for t in pool.imap(job, range(n), chunksize=16):
                trajs.append(t)
                bar.update()
    else:
        for i in range(n):
            trajs.append(job(i))
            bar.update()
    bar.close()
    perm = np.random.default_rng(seed).permutation(n)
    n_test = max(1, int(round(TEST_FRACTION * n)))
    test_ids, train_ids = np.sort(perm[:n_test]), np.sort(perm[n_test:])
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    train, test = _stack(trajs, train_ids), _stack(trajs, test_ids)
    np.savez_compressed(out / "train.npz", **train)
    np.savez_compressed(out / "test.npz", **test)
    meta = {"format": DATA_FORMAT, "dim": dim, "kind": kind, "n": n, "seed": seed, "step": step,
            "test_fraction": TEST_FRACTION, "agent_radius": DEFAULT_AGENT_RADIUS, "goal_radius": DEFAULT_GOAL_RADIUS,
            "units_per_metre": UNITS_PER_METRE, "n_train": int(len(train["agent"])), "n_test": int(len(test["agent"])),
            "n_train_traj": int(len(train_ids)), "n_test_traj": int(len(test_ids)),
            "workers": workers, "backend": getattr(backend, "name", "local"),
            "wall_time_s": round(time.perf_counter() - t0, 2)}
    if kind == "rot":
        off = syn.true_care_offset(dim)
        meta["true_care_offset"] = float(off) if dim == 2 else off.as_rotvec().tolist()
        meta["true_care_offset_repr"] = "angle_rad" if dim == 2 else "rotvec"
        meta["changing_fraction_train"] = float(train["changing"].mean())
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    return meta


def load(directory: Union[str, Path], split: str) -> Dict[str, np.ndarray]:
    """Arrays of `split` ('train' or 'test') of a data set directory, with its meta under 'meta'."""
    directory = Path(directory)
    if split not in ("train", "test"):
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
    meta_path = directory / "meta.json"
    if not meta_path.exists():
        raise FileNotFoundError(f"{meta_path} not found: generate the data first with `opa data generate`")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != DATA_FORMAT:
        raise ValueError(f"{meta_path}: field 'format' is {meta.get('format')!r}, this code reads format {DATA_FORMAT}")
    with np.load(directory / f"{split}.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["meta"] = meta
    return arrays
