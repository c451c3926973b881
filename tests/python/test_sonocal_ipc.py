"""The Python twins of the live messages (python/sonocal_ipc) against ipc/layout.json, the
numbers the Rust types are checked against too (ipc/src/lib.rs): size, alignment, every
field's offset and size, and the type names the services register. For tests/python_ipc.rs.

usage: python test_sonocal_ipc.py REPO_ROOT
"""
import ctypes
import json
import os
import sys

root = sys.argv[1]
sys.path.insert(0, os.path.join(root, "python"))
import sonocal_ipc  # noqa: E402

with open(os.path.join(root, "ipc", "layout.json")) as f:
    want = json.load(f)["messages"]
errors = []
names = {m.type_name(): m for m in sonocal_ipc.MESSAGES}
if set(names) != set(want):
    errors.append(f"messages {sorted(names)} vs layout.json's {sorted(want)}")
for name, m in names.items():
    w = want.get(name, {})
    if ctypes.sizeof(m) != w.get("size") or ctypes.alignment(m) != w.get("align"):
        errors.append(f"{name}: size {ctypes.sizeof(m)} align {ctypes.alignment(m)}, "
                      f"layout.json {w.get('size')} {w.get('align')}")
    got = [[f, getattr(m, f).offset, getattr(m, f).size] for f, _ in m._fields_]
    if got != w.get("fields"):
        errors.append(f"{name}: fields {got} vs layout.json {w.get('fields')}")
if errors:
    print("\n".join(errors), file=sys.stderr)
    sys.exit(1)
print(f"sonocal_ipc: {len(names)} messages match ipc/layout.json")
