"""Run a callback when a module finishes importing (no imports of its own: this runs at Python start-up).

Gymnasium 1.x no longer loads the ``gymnasium.envs`` entry-point plugins, and ManiSkill 3.0.1 has no
plugin mechanism, so a plain ``python -m mani_skill.examples.demo_random_action -e OPA-...`` never
imports this package. The installed start-up file ``opa_maniskill_gym_envs.pth`` (written by
setup.py into site-packages) executes this file, which registers our env ids the moment
``gymnasium`` has been imported by anybody (`install()` below): ``import opa_tasks`` is the cheap
lazy registration (0.15 s, no simulator), so processes that never import gymnasium pay only for
reading this file.

`when_imported` is also used by `opa_tasks.registration` to put lazy entries into ManiSkill's own
registry once ``mani_skill.utils.registration`` is imported.
"""
import sys

_WATCHED = {}  # module name -> [callbacks]


class _PostImportFinder:
    """A meta path finder that finds nothing itself: it wraps the real loader of watched modules so
    the callbacks run right after the module's code has executed."""

    _busy = False

    @classmethod
    def find_spec(cls, fullname, path=None, target=None):
        if fullname not in _WATCHED or cls._busy:
            return None
        import importlib.util

        cls._busy = True
        try:
            spec = importlib.util.find_spec(fullname)
        finally:
            cls._busy = False
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        inner = spec.loader.exec_module

        def exec_module(module):
            inner(module)
            for callback in _WATCHED.pop(fullname, []):
                try:
                    callback(module)
                except Exception as exc:  # a broken hook must never break the import it watches
                    print(f"opa_tasks: registration hook for {fullname} failed: {exc!r}", file=sys.stderr)

        spec.loader.exec_module = exec_module
        return spec

    @classmethod
    def invalidate_caches(cls):
        pass


def when_imported(name, callback):
    """Call `callback(module)` once `name` is imported (right away if it already is)."""
    mod = sys.modules.get(name)
    spec = getattr(mod, "__spec__", None)
    if mod is not None and not getattr(spec, "_initializing", False):
        callback(mod)
        return
    _WATCHED.setdefault(name, []).append(callback)
    if not any(f is _PostImportFinder for f in sys.meta_path):
        sys.meta_path.insert(0, _PostImportFinder)


def _register_opa_envs(_gymnasium):
    import opa_tasks  # noqa: F401  (its import registers the OPA env ids, lazily)


def install():
    """What the start-up .pth runs: register the OPA env ids whenever gymnasium gets imported."""
    when_imported("gymnasium", _register_opa_envs)
