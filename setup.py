"""The package list for setuptools (the rest of the configuration is in pyproject.toml): every package
under torchmove/, plus torchmove.robots, which lives in the top-level robots/ folder
(``[tool.setuptools.package-dir]``) and which automatic discovery cannot see there."""
from setuptools import find_packages, setup

setup(packages=find_packages(include=["torchmove", "torchmove.*"]) + ["torchmove.robots"])
