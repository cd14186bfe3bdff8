"""Maps the layer folders at the repository's top onto the one `spinemotion` package.

The metadata lives in pyproject.toml; this file only lists packages, because setuptools cannot
discover sub-packages under a `package-dir` mapping from pyproject.toml alone.
"""

from setuptools import find_packages, setup

LAYERS = {
    "spinemotion": "spinemotion",
    "spinemotion.drivers": "drivers",
    "spinemotion.control": "control",
    "spinemotion.perception": "perception",
    "spinemotion.fusion": "fusion",
    "spinemotion.mock_hw": "mock_hw",
}


def _packages() -> list[str]:
    packages = []
    for package, folder in LAYERS.items():
        packages.append(package)
        packages += [f"{package}.{sub}" for sub in find_packages(folder)]
    return sorted(set(packages))


setup(package_dir=LAYERS, packages=_packages())
