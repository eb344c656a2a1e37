"""
Build step for the RL Zoo start-up hook; the package metadata lives in setup.cfg.

`python -m rl_zoo3.train --algo anq` needs ANQ registered before the zoo builds its argument
parser, and the zoo has no plugin mechanism, so the install puts two files at the top of
site-packages: `sb3_anq_zoo.pth` (one line, run by Python's `site` at start-up) and the module it
imports, `_sb3_anq_zoo_hook.py` (a copy of `sb3_anq/zoo/_hook.py`, standard library only).
Setuptools only installs files that are part of a package; this build sub-command adds them:

- a regular build (`pip install .`, wheels): into `build_lib`, which the wheel installs as is;
- an editable build (`pip install -e .`, PEP 660): into the unpacked editable wheel, because in
  that mode files written to `build_lib` are not installed. It also copies `hyperparams/anq.yml` and `anq_paper.yml`
  into the package of a regular build (an editable install reads it from the source tree).
"""

import pathlib
import shutil

from setuptools import Command, setup
from setuptools.command.build import build

ROOT = pathlib.Path(__file__).resolve().parent
PTH_NAME = "sb3_anq_zoo.pth"
HOOK_MODULE = "_sb3_anq_zoo_hook"
# One line: an `import` line of a .pth file is executed by `site`; a missing or broken hook module
# must not print a traceback in every Python program, hence the try/except.
PTH_LINE = (
    f'import sys; exec("try:\\n import {HOOK_MODULE}\\n {HOOK_MODULE}.install()\\n'
    'except Exception:\\n pass")\n'
)


class build_zoo_hook(Command):
    """Add the RL Zoo start-up hook (and the zoo hyperparameters) to the build."""

    description = "add the RL Zoo start-up hook (.pth + module) to the build"
    user_options: list = []

    def initialize_options(self) -> None:
        self.build_lib = None
        self.editable_mode = False  # set by setuptools for `pip install -e`
        self.outputs: list = []

    def finalize_options(self) -> None:
        self.set_undefined_options("build_py", ("build_lib", "build_lib"))

    def run(self) -> None:
        if self.editable_mode:
            target = pathlib.Path(self.get_finalized_command("install").install_lib)
            if not any(target.glob("*.dist-info")):
                raise RuntimeError(
                    f"sb3-anq: cannot find the editable wheel being built (looked in {target}); "
                    "this setuptools lays out editable builds differently. Use `pip install .`, "
                    "or a setuptools that `pip install -e .` of sb3-anq was tested with (>= 64)."
                )
        else:
            target = pathlib.Path(self.build_lib)
            for name in ("anq.yml", "anq_paper.yml"):
                yml = target / "sb3_anq" / "zoo" / "hyperparams" / name
                yml.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(ROOT / "hyperparams" / name, yml)
                self.outputs.append(str(yml))
        target.mkdir(parents=True, exist_ok=True)
        (target / PTH_NAME).write_text(PTH_LINE)
        shutil.copyfile(ROOT / "sb3_anq" / "zoo" / "_hook.py", target / f"{HOOK_MODULE}.py")
        self.outputs += [str(target / PTH_NAME), str(target / f"{HOOK_MODULE}.py")]

    def get_outputs(self) -> list:
        return list(self.outputs)

    def get_output_mapping(self) -> dict:
        return {}


class build_with_zoo_hook(build):
    sub_commands = [*build.sub_commands, ("build_zoo_hook", None)]


setup(cmdclass={"build": build_with_zoo_hook, "build_zoo_hook": build_zoo_hook})
