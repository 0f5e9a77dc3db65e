"""Print the requirements `make venv` installs, one per line, read from pyproject.toml (the one
place they are listed): the build backend, the runtime dependencies and the dev extra."""

import tomllib
from pathlib import Path

pyproject = tomllib.loads((Path(__file__).parent.parent / "pyproject.toml").read_text())
project = pyproject["project"]
build = pyproject["build-system"]["requires"]
print("\n".join([*build, *project["dependencies"], *project["optional-dependencies"]["dev"]]))
