"""The CLI's help names what exists."""

from __future__ import annotations

import pytest

from swarmd.cli import main
from swarmd.fuzz import TARGETS
from swarmd.sim.experiments import EXPERIMENTS


def test_experiment_help_lists_every_registered_experiment(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit):
        main(["experiment", "--help"])
    text = "".join(capsys.readouterr().out.split())  # argparse wraps lines at hyphens
    missing = [name for name in EXPERIMENTS if name not in text]
    assert not missing, missing


def test_fuzz_help_lists_every_target(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["fuzz", "--help"])
    text = capsys.readouterr().out
    assert all(name in text for name in TARGETS)


def test_version_is_the_package_version(capsys: pytest.CaptureFixture[str]) -> None:
    import tomllib
    from importlib.metadata import PackageNotFoundError, version
    from pathlib import Path

    import swarmd

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    pyproject = Path(swarmd.__file__).resolve().parent.parent / "pyproject.toml"
    try:
        expected = version("swarmd")
    except PackageNotFoundError:  # a source tree: pyproject's
        expected = tomllib.loads(pyproject.read_text())["project"]["version"]
    assert capsys.readouterr().out == f"swarmd {expected}\n"
    assert swarmd.__version__ == expected  # what the nodes and recordings say they run
