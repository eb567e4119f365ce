"""The package list, which pyproject.toml cannot express: the torchrl_bpr packages, and the
repository's zoo/ as the package data torchrl_bpr._zoo, every library folder in it (found by
family name by torchrl_bpr.zoo, so a new folder ships without code changes). The rest of the
metadata is in pyproject.toml."""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["torchrl_bpr*"]), "torchrl_bpr._zoo"],
    package_dir={"torchrl_bpr._zoo": "zoo"},
    package_data={
        "torchrl_bpr": ["py.typed"],
        "torchrl_bpr._zoo": ["*/manifest.json", "*/results.json", "*/tasks/*/*.pt"],
    },
)
