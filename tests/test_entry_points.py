"""Every console script of pyproject.toml names a main function of a module that also runs
as `python -m <module>`."""

from __future__ import annotations

import importlib
import pathlib
import subprocess
import sys
import tomllib

REPO = pathlib.Path(__file__).resolve().parent.parent


def _scripts() -> dict[str, str]:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


def test_console_scripts_name_main_functions_of_runnable_modules():
    scripts = _scripts()
    assert {"prioreye-train", "prioreye-epdms", "prioreye-demo", "prioreye-bank"} <= set(scripts)
    for name, target in scripts.items():
        module_name, _, function = target.partition(":")
        module = importlib.import_module(module_name)
        assert function == "main" and callable(module.main), name
        source = pathlib.Path(module.__file__).read_text()
        # `python -m package` runs package/__main__.py; any other module runs its own guard.
        runnable = module_name.endswith("__main__") or 'if __name__ == "__main__":' in source
        assert runnable, f"{module_name} does not run as python -m {module_name}"
        if module_name.endswith(".cli"):  # memory_bank.cli behind python -m memory_bank
            package = module_name.rsplit(".", 1)[0]
            assert (REPO / package / "__main__.py").is_file()


def test_every_runnable_module_is_a_console_script():
    """The other way round: a module of the installed packages that runs as `python -m`
    (its own guard, or a package's __main__.py) has a console script."""
    targets = {target.partition(":")[0] for target in _scripts().values()}
    packages = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    roots = [pattern.rstrip("*") for pattern in packages["packages"]["find"]["include"]]
    missing = []
    for root in roots:
        for path in sorted((REPO / root).rglob("*.py")):
            module = ".".join(path.relative_to(REPO).with_suffix("").parts)
            if path.name == "__main__.py":
                # memory_bank/__main__.py hands over to memory_bank.cli
                if module not in targets and f"{module.rsplit('.', 1)[0]}.cli" not in targets:
                    missing.append(module)
            elif 'if __name__ == "__main__":' in path.read_text() and module not in targets:
                missing.append(module)
    assert not missing, f"runnable modules without a console script: {missing}"


def test_train_main_runs_as_a_module():
    shown = subprocess.run(
        [sys.executable, "-m", "train.main", "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=False,
    )
    assert shown.returncode == 0 and "--workdir" in shown.stdout
