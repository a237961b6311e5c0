"""Packages by discovery: the three top-level folders install as one namespace (``tiles`` as ``parkingtwin.tiles``,
``service`` as ``parkingtwin.service``); everything else is in pyproject.toml."""

from setuptools import find_packages, setup

FOLDERS = {"parkingtwin": "parkingtwin", "tiles": "parkingtwin.tiles", "service": "parkingtwin.service"}

setup(
    package_dir={name: folder for folder, name in FOLDERS.items()},
    packages=[FOLDERS[p.split(".")[0]] + p[len(p.split(".")[0]):]
              for folder in FOLDERS for p in find_packages(include=[folder, f"{folder}.*"])],
)
