"""Package layout only (metadata lives in pyproject.toml): the top-level ``configs/`` and
``scenes/`` folders ship inside the wheel as ``lfsim/configs`` and ``lfsim/scenes``, so an
installed lfsim finds its cameras and example scenes (lfsim.common.resources). pyproject.toml alone
cannot map a folder outside the package into it while also finding the packages."""

from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["lfsim", "lfsim.*", "lftrain", "lftrain.*"])
    + ["lfsim.configs", "lfsim.scenes"],
    package_dir={"lfsim.configs": "configs", "lfsim.scenes": "scenes"},
    package_data={"lfsim.configs": ["*.toml"], "lfsim.scenes": ["*.xml"]},
)
