"""Only what pyproject.toml cannot say: install the start-up hook that makes the OPA env ids known to
ManiSkill's command-line tools run from a plain shell (docs/tasks.md, "ManiSkill's tools").

Gymnasium >= 1.0 no longer loads ``gymnasium.envs`` entry-point plugins and ManiSkill 3.0.1 has none,
so the package installs ``opa_maniskill_gym_envs.pth`` into site-packages. Python runs its single
line at start-up: it locates the ``opa_tasks`` package *without importing it* and executes
opa_tasks/_gym_hook.py, which waits for ``gymnasium`` to be imported and then imports ``opa_tasks``
(the cheap, lazy registration). Any error is swallowed, so a checkout without the hook file (or a
broken one) never breaks the interpreter. Works for wheels (build_py) and editable installs.
"""
from setuptools import setup
from setuptools.command.build_py import build_py

PTH_NAME = "opa_maniskill_gym_envs.pth"
PTH_LINE = (
    "import sys; exec(\"try:\\n import importlib.util as _u, os as _o\\n _s = _u.find_spec('opa_tasks')\\n"
    " _f = _o.path.join(list(_s.submodule_search_locations)[0], '_gym_hook.py')\\n"
    " _g = {'__name__': 'opa_tasks_gym_hook'}\\n exec(compile(open(_f).read(), _f, 'exec'), _g)\\n _g['install']()\\n"
    "except Exception:\\n pass\\n\")\n"
)


class BuildPyWithPth(build_py):
    def run(self):
        super().run()
        if not getattr(self, "editable_mode", False):
            import os

            path = os.path.join(self.build_lib, PTH_NAME)
            with open(path, "w") as f:
                f.write(PTH_LINE)
            self._pth_outputs = [path]

    def get_outputs(self, include_bytecode=True):
        return super().get_outputs(include_bytecode) + list(getattr(self, "_pth_outputs", []))


cmdclass = {"build_py": BuildPyWithPth}

try:  # editable installs (pip install -e): add the .pth to the editable wheel
    from setuptools.command.editable_wheel import editable_wheel

    if hasattr(editable_wheel, "_select_strategy"):
        class _StrategyWithPth:
            def __init__(self, inner):
                self.inner = inner

            def __enter__(self):
                self.inner.__enter__()
                return self

            def __exit__(self, *exc):
                return self.inner.__exit__(*exc)

            def __call__(self, wheel, files, mapping):
                self.inner(wheel, files, mapping)
                wheel.writestr(PTH_NAME, PTH_LINE.encode())

        class EditableWheelWithPth(editable_wheel):
            def _select_strategy(self, *args, **kwargs):
                return _StrategyWithPth(super()._select_strategy(*args, **kwargs))

        cmdclass["editable_wheel"] = EditableWheelWithPth
except ImportError:
    pass

setup(cmdclass=cmdclass)
