"""Outside methods and pose estimators: found by import path or entry point, checked, identified.

`--methods` and `--poses` take, besides the built-in names, a `module:attr` import path
(`mypkg.methods:MyMethod`) or the name of an entry point of an installed package (group
`opa.methods` / `opa.perception`). Everything is loaded and checked against its contract
(`policies.baselines.base.contract_problems`, `perception.contract`) when the options are parsed,
so a typo or a wrong object is a ValueError naming the flag before any scene is built or cell run.

Identity: a plug-in's numbers depend on its code, so the results file records, for each plug-in,
its import target, the sha256 of the file that defines it and its distribution's version
(`identity`); resuming with changed code is refused like any other change of configuration.
"""
from __future__ import annotations

import hashlib
import importlib
import inspect
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, Optional, Tuple

METHOD_GROUP = "opa.methods"
PERCEPTION_GROUP = "opa.perception"
BUILTIN_POSES = {"gt": "perception.contract:GroundTruthEstimator",
                 "perception": "perception.contract:MarkerIcpEstimator"}


@dataclass(frozen=True)
class Plugin:
    """One outside object as found: `spec` as the user gave it, `target` the `module:attr` it
    resolved to, `origin` how ("import path" or "entry point <group>"), `version` of the
    distribution that declares the entry point (None for a bare import path)."""

    spec: str
    target: str
    origin: str
    version: Optional[str] = None
    sha256: Optional[str] = None  # of the file that defines the object

    def identity(self) -> dict:
        return {"target": self.target, "origin": self.origin, "version": self.version, "sha256": self.sha256}


def _entry_points(group: str) -> dict:
    from importlib.metadata import entry_points

    return {ep.name: ep for ep in entry_points(group=group)}


def _file_sha256(obj, module) -> Optional[str]:
    try:
        path = inspect.getsourcefile(obj) or getattr(module, "__file__", None)
    except TypeError:  # an instance or builtin: the module's file
        path = getattr(module, "__file__", None)
    if not path or not Path(path).is_file():
        return None
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def load(spec: str, group: str, flag: str, builtin: Iterable[str] = ()) -> Tuple[object, Plugin]:
    """The object `spec` names (an import path `module:attr` or an entry point name of `group`),
    ValueError naming `flag` and what was looked for when it cannot be found or imported."""
    spec = str(spec).strip()
    eps = _entry_points(group)
    version = None
    if ":" in spec:
        target, origin = spec, "import path"
    elif spec in eps:
        target, origin = eps[spec].value.replace(" ", ""), f"entry point {group}"
        dist = getattr(eps[spec], "dist", None)
        version = getattr(dist, "version", None)
    else:
        raise ValueError(f"{flag}: {spec!r} is not a built-in name ({', '.join(builtin)}), a 'module:attr' import path "
                         f"or the name of an installed entry point of group {group!r} (installed: {sorted(eps)})")
    mod_name, _, attr = target.partition(":")
    if not mod_name or not attr:
        raise ValueError(f"{flag}: {spec!r}: expected 'module:attr', e.g. mypkg.methods:MyMethod")
    try:
        module = importlib.import_module(mod_name)
    except Exception as exc:  # ImportError, and whatever the module raises while importing
        raise ValueError(f"{flag}: {spec!r}: cannot import module {mod_name!r} ({type(exc).__name__}: {exc}); "
                         "is its package installed or on PYTHONPATH?") from None
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"{flag}: {spec!r}: module {mod_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj, Plugin(spec, target, origin, version, _file_sha256(obj, module))


# ------------------------------------------------------------------------------------------------
# methods


def is_builtin_method(name: str) -> bool:
    from policies.baselines import METHODS

    return name in METHODS


def load_method(spec: str) -> Tuple[type, Plugin]:
    """An outside adaptation method class, checked against the contract."""
    from policies.baselines import METHODS, contract_problems

    obj, plugin = load(spec, METHOD_GROUP, "--methods", METHODS)
    problems = contract_problems(obj)
    if problems:
        raise ValueError(f"--methods: {spec!r} ({plugin.target}) does not satisfy the adaptation-method contract: "
                         f"it {'; it '.join(problems)}. See docs/benchmark.md, 'The method contract'")
    return obj, plugin


def method_class_of(name: str) -> type:
    """The class of a built-in or outside method (the harness builds one per cell from it)."""
    from policies.baselines import method_class

    return method_class(name) if is_builtin_method(name) else load_method(name)[0]


def method_identities(methods: Iterable[str]) -> Dict[str, dict]:
    """{spec: identity} of the outside methods among `methods` (built-ins are the repository's)."""
    return {m: load_method(m)[1].identity() for m in methods if not is_builtin_method(m)}


def builtin_method_settings(methods: Iterable[str]) -> Dict[str, dict]:
    """{name: settings} of the built-in methods among `methods`
    (`policies.baselines.base.AdaptationMethod.settings`: work costs, hyperparameters)."""
    from policies.baselines import method_class

    return {m: method_class(m).settings() for m in methods if is_builtin_method(m)}


# ------------------------------------------------------------------------------------------------
# pose estimators


def load_estimator(spec: str):
    """(estimator instance, Plugin or None for a built-in) of `--poses spec`, checked."""
    spec = str(spec).strip()
    if spec in BUILTIN_POSES:
        mod, _, attr = BUILTIN_POSES[spec].partition(":")
        return getattr(importlib.import_module(mod), attr)(), None
    obj, plugin = load(spec, PERCEPTION_GROUP, "--poses", BUILTIN_POSES)
    where = f"--poses: {spec!r} ({plugin.target})"
    if isinstance(obj, type):
        try:
            obj = obj()
        except Exception as exc:
            raise ValueError(f"{where}: cannot be built with no arguments ({type(exc).__name__}: {exc}); "
                             "an estimator class must take none") from None
    est = getattr(obj, "estimate", None)
    if not callable(est):
        raise ValueError(f"{where} does not satisfy the pose-estimator contract: it has no method "
                         "estimate(observation, catalogue) -> SceneGraph. See docs/benchmark.md, 'The perception contract'")
    try:
        inspect.signature(est).bind(None, None)
    except TypeError as exc:
        raise ValueError(f"{where}: estimate() must take (observation, catalogue): {exc}") from None
    except ValueError:
        pass
    return obj, plugin


def check_poses(spec: str) -> str:
    """`--poses` value, checked (loads an outside estimator once); returns it stripped."""
    load_estimator(spec)
    return str(spec).strip()


def poses_identity(spec: str):
    """What `--poses` contributes to a run's identity: the built-in name, or the plug-in's identity."""
    est, plugin = load_estimator(spec)
    return spec if plugin is None else {"estimator": spec, **plugin.identity()}


def scene_seed(seed: int, label: str) -> int:
    """The seed an estimator gets for one scene: fixed by the run seed and the scene label."""
    import numpy as np

    return int(np.random.SeedSequence([int(seed), zlib.crc32(label.encode())]).generate_state(1)[0] % (2 ** 31))


def estimate_graph(estimator, spec: str, env, obs: Optional[dict], label: str, seed: int):
    """The scene graph `estimator` makes of the env's current scene, checked (ValueError naming
    `--poses spec` and the scene when it breaks the contract)."""
    from perception.contract import check_scene_graph, observation_for, uses_cameras

    observation = observation_for(env, obs, label, scene_seed(seed, label), uses_cameras(estimator))
    catalogue = env.unwrapped.catalogue
    who = f"--poses {spec}, scene {label}"
    try:
        graph = estimator.estimate(observation, catalogue)
    except Exception as exc:
        raise ValueError(f"{who}: estimate() raised {type(exc).__name__}: {exc}") from exc
    return check_scene_graph(graph, catalogue, who)
