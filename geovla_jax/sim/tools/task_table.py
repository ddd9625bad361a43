"""The command that writes LIBERO's 130 task definitions as a data file from LIBERO's BDDL files.

    pip download --no-deps hf-libero==0.1.4 -d /tmp/libero      # MIT licence; BDDL files only are read
    python -m geovla_jax.sim.tools.task_table --source=/tmp/libero/hf_libero-0.1.4-py3-none-any.whl

reads `libero/libero/bddl_files/<suite>/<task>.bddl` and the suite order of
`libero/libero/benchmark/libero_suite_task_map.py` (read as a literal, never imported) from the wheel
or from an unpacked copy, and writes `geovla_jax/sim/data/libero_tasks.json`: per suite, in LIBERO's
order, each task's facts — name, LIBERO's instruction (the file-name rule of LIBERO's benchmark) and the
file's `(:language ...)`, scene, fixtures and objects with their categories, the regions that its
predicates name with their ranges and yaw, init and goal predicates. At run time `suites.load_table()`
reads only that file (no package, no network). One task per line, so a regenerated table diffs by task.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import zipfile

from geovla_jax.sim.suites import SUITES, TABLE_PATH, TableError
from geovla_jax.sim.tools import bddl

BDDL_DIR = "libero/libero/bddl_files"
SUITE_MAP = "libero/libero/benchmark/libero_suite_task_map.py"


def _num(x: float) -> float:
    return round(float(x), 6)          # BDDL writes 0.060000000000000005; six decimals keep every range exact


def task_record(problem: bddl.Problem, suite: str, index: int, name: str) -> dict:
    """The facts of one parsed BDDL file, as the table stores them (regions: those a predicate names)."""
    used = {arg for atom in problem.init + problem.goal for arg in atom.args}
    return {
        "suite": suite, "index": index, "name": name, "instruction": bddl.instruction_from_name(name),
        "language": problem.language, "problem": problem.problem, "scene": bddl.scene_of(name, suite),
        "fixtures": dict(problem.fixtures), "objects": dict(problem.objects),
        "regions": {full: {"target": r.target, "name": r.name, "ranges": [[_num(v) for v in row] for row in r.ranges],
                           "yaw": None if r.yaw is None else [_num(v) for v in r.yaw]}
                    for full, r in problem.regions.items() if full in used},
        "init": [[a.predicate, *a.args] for a in problem.init],
        "goal": [[a.predicate, *a.args] for a in problem.goal],
        "obj_of_interest": list(problem.obj_of_interest),
    }


def suite_order(source_text: str, where: str = SUITE_MAP) -> dict:
    """{suite: [task names]} from the text of LIBERO's libero_suite_task_map.py (a dict literal)."""
    tree = ast.parse(source_text, where)
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "libero_task_map" for t in node.targets):
            try:
                order = ast.literal_eval(node.value)
            except ValueError as e:
                raise TableError(f"{where}: libero_task_map is not a literal dict of lists: {e}") from None
            missing = [s for s in SUITES if s not in order]
            if missing:
                raise TableError(f"{where}: libero_task_map lacks suite(s) {missing}")
            return {s: list(order[s]) for s in SUITES}
    raise TableError(f"{where}: no `libero_task_map = {{...}}` assignment")


class _Source:
    """Files of LIBERO's package from a wheel (zip) or an unpacked directory."""

    def __init__(self, path: str):
        self.path = path
        self.zip = zipfile.ZipFile(path) if zipfile.is_zipfile(path) else None
        if self.zip is None and not os.path.isdir(path):
            raise TableError(f"--source={path!r} is neither a wheel/zip nor a directory")

    def read(self, rel: str) -> str:
        try:
            if self.zip is not None:
                return self.zip.read(rel).decode()
            with open(os.path.join(self.path, rel)) as f:
                return f.read()
        except (KeyError, FileNotFoundError):
            raise TableError(f"{self.path}: has no {rel}") from None


def build(source: str) -> dict:
    """The whole table from LIBERO's files under `source` (wheel or directory)."""
    src = _Source(source)
    order = suite_order(src.read(SUITE_MAP))
    suites = {}
    for suite in SUITES:
        records = []
        for i, name in enumerate(order[suite]):
            rel = f"{BDDL_DIR}/{suite}/{name}.bddl"
            records.append(task_record(bddl.parse(src.read(rel), rel), suite, i, name))
        suites[suite] = records
    return {"source": os.path.basename(source), "suites": suites}


def dumps(table: dict) -> str:
    """JSON with one task per line."""
    lines = ["{", f' "source": {json.dumps(table["source"])},', ' "suites": {']
    for k, suite in enumerate(SUITES):
        tasks = table["suites"][suite]
        lines.append(f"  {json.dumps(suite)}: [")
        lines += [f"   {json.dumps(t, separators=(',', ':'))}{',' if j + 1 < len(tasks) else ''}"
                  for j, t in enumerate(tasks)]
        lines.append("  ]" + ("," if k + 1 < len(SUITES) else ""))
    lines += [" }", "}"]
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--source", required=True, help="hf-libero wheel (.whl) or an unpacked package directory")
    p.add_argument("--out", default=TABLE_PATH)
    args = p.parse_args(argv)
    table = build(args.source)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        f.write(dumps(table))
    counts = {s: len(t) for s, t in table["suites"].items()}
    print(f"wrote {sum(counts.values())} tasks {counts} to {args.out}")


if __name__ == "__main__":
    main()
