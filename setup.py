"""Package list of the build (the metadata is in pyproject.toml).

The Hydra configs stay in the top-level ``conf/`` folder and install as the package ``romnistereo.conf`` (the apps
read ``pkg://romnistereo.conf``); pyproject.toml alone cannot map one folder outside ``src/`` next to a package
search, so the search is here.
"""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages("src"), "hydra_plugins.romnistereo_slurm", "hydra_plugins.romnistereo_study",
              "romnistereo.conf"],
    package_dir={"": "src", "romnistereo.conf": "conf"},
)
