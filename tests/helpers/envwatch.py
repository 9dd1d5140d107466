"""Import modules and report every environment variable that romnistereo's own code sets or removes meanwhile.

    python tests/helpers/envwatch.py MODULE[:FUNCTION] [...]

imports each MODULE (and calls its FUNCTION without arguments where one is named) and prints one JSON list of ``{"importing", "variable", "value", "where"}`` (``where`` = ``file:line`` of the code that
wrote ``os.environ``). Writes by third-party code (OpenCV, Lightning and torch set a few when imported) are left
out: the rule is that importing one of our modules sets nothing, not what the dependencies do.
"""

from __future__ import annotations

import importlib
import json
import os
import sys
from pathlib import Path

#: romnistereo's source folder, found without importing the package (importing it is what is being watched).
PACKAGE = Path(importlib.util.find_spec("romnistereo").origin).resolve().parent  # type: ignore[arg-type, union-attr]
#: Where os.environ's own methods live (frozen modules: named by module, not by file).
_MAPPING_MODULES = {"os", "_collections_abc"}


def _writer() -> str | None:
    """``file:line`` of the first caller outside os / collections.abc, if it is romnistereo's code."""
    frame = sys._getframe(2)
    while frame is not None and frame.f_globals.get("__name__") in _MAPPING_MODULES:
        frame = frame.f_back
    if frame is None:
        return None
    path = Path(frame.f_code.co_filename).resolve()
    return f"{path}:{frame.f_lineno}" if path.is_relative_to(PACKAGE) else None


def main(modules: list[str]) -> None:
    writes: list[dict[str, str | None]] = []
    importing = [""]
    environ = type(os.environ)
    setitem, delitem = environ.__setitem__, environ.__delitem__

    def recording_setitem(self: os._Environ, key: str, value: str) -> None:  # type: ignore[type-arg]
        where = _writer()
        if where is not None:
            writes.append({"importing": importing[0], "variable": key, "value": value, "where": where})
        setitem(self, key, value)

    def recording_delitem(self: os._Environ, key: str) -> None:  # type: ignore[type-arg]
        where = _writer()
        if where is not None:
            writes.append({"importing": importing[0], "variable": key, "value": None, "where": where})
        delitem(self, key)

    environ.__setitem__ = recording_setitem  # type: ignore[method-assign]
    environ.__delitem__ = recording_delitem  # type: ignore[method-assign]
    for name in modules:
        importing[0] = name
        module_name, _, function = name.partition(":")
        module = importlib.import_module(module_name)
        if function:
            getattr(module, function)()
    print(json.dumps(writes))


if __name__ == "__main__":
    main(sys.argv[1:])
