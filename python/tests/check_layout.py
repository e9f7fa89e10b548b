#!/usr/bin/env python3
"""Checks the generated ctypes structures against the Rust layout.

    quadstate schema --json > layout.json
    python3 python/tests/check_layout.py layout.json

For every type: its size, its alignment, and every field's name, order, offset, size,
element type and array dimensions must be what the Rust compiler laid out (the JSON comes
from `offset_of!`/`size_of` on the Rust types); every topic's payload class must be the
Rust topic's. Needs only the standard library (it loads `messages.py` by path, not the
package, whose API needs iceoryx2). Prints one line per mismatch; exit 1 when there is any.
"""

from __future__ import annotations

import ctypes
import importlib.util
import json
import pathlib
import sys
from types import ModuleType
from typing import Any, List, Tuple

SCALARS = {
    ctypes.c_uint8: "u8",
    ctypes.c_uint32: "u32",
    ctypes.c_uint64: "u64",
    ctypes.c_double: "f64",
}


def load_messages() -> ModuleType:
    path = pathlib.Path(__file__).resolve().parent.parent / "quadstate" / "messages.py"
    spec = importlib.util.spec_from_file_location("quadstate_messages_under_test", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def elem_and_dims(ctype: Any) -> Tuple[str, List[int]]:
    dims = []
    while hasattr(ctype, "_length_") and hasattr(ctype, "_type_"):
        dims.append(ctype._length_)
        ctype = ctype._type_
    name = SCALARS.get(ctype, getattr(ctype, "__name__", repr(ctype)))
    return name, dims


def check(layout: Any, m: ModuleType) -> List[str]:
    problems = []
    for t in layout["types"]:
        cls = getattr(m, t["name"], None)
        if cls is None:
            problems.append(f"{t['name']}: no such class")
            continue
        if cls.type_name() != t["type_name"]:
            problems.append(f"{t['name']}: type name {cls.type_name()!r}, Rust {t['type_name']!r}")
        if ctypes.sizeof(cls) != t["size"]:
            problems.append(f"{t['name']}: size {ctypes.sizeof(cls)}, Rust {t['size']}")
        if ctypes.alignment(cls) != t["align"]:
            problems.append(f"{t['name']}: alignment {ctypes.alignment(cls)}, Rust {t['align']}")
        py_fields = [f[0] for f in cls._fields_]
        rust_fields = [f["name"] for f in t["fields"]]
        if py_fields != rust_fields:
            problems.append(f"{t['name']}: fields {py_fields}, Rust {rust_fields}")
        types = dict(cls._fields_)
        for f in t["fields"]:
            if f["name"] not in types:
                continue
            desc = getattr(cls, f["name"])
            if desc.offset != f["offset"]:
                problems.append(f"{t['name']}.{f['name']}: offset {desc.offset}, Rust {f['offset']}")
            if desc.size != f["size"]:
                problems.append(f"{t['name']}.{f['name']}: size {desc.size}, Rust {f['size']}")
            elem, dims = elem_and_dims(types[f["name"]])
            if (elem, dims) != (f["elem"], f["dims"]):
                problems.append(
                    f"{t['name']}.{f['name']}: {elem} × {dims}, Rust {f['elem']} × {f['dims']}"
                )
    py_topics = {name: topic.payload.__name__ for name, topic in m.TOPICS.items()}
    rust_topics = {t["name"]: t["payload"] for t in layout["topics"]}
    if py_topics != rust_topics:
        problems.append(f"topics {py_topics}, Rust {rust_topics}")
    return problems


def main() -> int:
    layout = json.loads(pathlib.Path(sys.argv[1]).read_text())
    m = load_messages()
    problems = check(layout, m)
    for p in problems:
        print(p)
    fields = sum(len(t["fields"]) for t in layout["types"])
    print(f"check_layout: {len(layout['types'])} types, {fields} fields, "
          f"{len(layout['topics'])} topics, {len(problems)} mismatches")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
