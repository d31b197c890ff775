"""Convert the pyCAS campus (MIT, shared/reference/pycas-campus) into a multicas campus TOML file.

Usage: python tools/convert_pycas_campus.py MAP.txt MAP_INFO.json OUT.toml
Feature names are renamed to the multicas vocabulary: doorsize -> size, doorcolor -> color,
doortype -> mechanism, streettype -> street.
"""

from __future__ import annotations

import ast
import json
import sys
from pathlib import Path

RENAME = {"doorsize": "size", "doorcolor": "color", "doortype": "mechanism", "streettype": "street"}
VALUE = {"twoway": "two_way", "oneway": "one_way"}


def main(map_path: str, info_path: str, out_path: str) -> None:
    rows = [line.split() for line in Path(map_path).read_text().splitlines() if line.strip()]
    info = {ast.literal_eval(k): v for k, v in json.loads(Path(info_path).read_text()).items()}
    cells = {(r, c): t for r, row in enumerate(rows) for c, t in enumerate(row)}
    values: dict[str, dict[str, list[str]]] = {"door": {}, "crosswalk": {}}
    obstacles = []
    for (r, c), token in sorted(cells.items()):
        if token not in "CD":
            continue
        kind = "door" if token == "D" else "crosswalk"
        attrs = {RENAME.get(k, k): VALUE.get(v, v) for k, v in info[(r, c)].items() if k != "obstacle"}
        for k, v in attrs.items():
            values[kind].setdefault(k, [])
            if v not in values[kind][k]:
                values[kind][k].append(v)
        obstacles.append(((r, c), attrs))
    order = {"size": ["small", "medium", "large"], "visibility": ["low", "high"]}
    lines = [
        f'name = "{Path(out_path).stem}"',
        'description = "The pyCAS campus of the seed paper, converted for side-by-side comparison."',
        'attribution = "Map and features from pyCAS by cbasich, MIT License (c) 2020 cbasich."',
        'grid = """',
        *(" ".join(row) for row in rows),
        '"""',
        "",
    ]
    for kind, dyn in (("door", ("state", ["closed", "open"])), ("crosswalk", ("traffic", ["empty", "light", "busy"]))):
        lines.append(f"[features.{kind}]")
        for k, vs in values[kind].items():
            vs = sorted(vs, key=order[k].index) if k in order else sorted(vs)
            lines.append(f"{k} = {json.dumps(vs)}")
        lines.append(f"{dyn[0]} = {json.dumps(dyn[1])}")
        lines.append("")
    lines += [
        "[features.global]",
        'time_of_day = ["morning", "midday", "afternoon"]',
        "",
        "[active]",
        'door = ["region", "state"]',
        'crosswalk = ["region", "traffic"]',
        "global = []",
        "",
    ]
    for (r, c), attrs in obstacles:
        lines.append("[[obstacle]]")
        lines.append(f"at = [{r}, {c}]")
        lines.extend(f'{k} = "{v}"' for k, v in attrs.items())
        lines.append("")
    Path(out_path).write_text("\n".join(lines))


if __name__ == "__main__":
    main(*sys.argv[1:4])
