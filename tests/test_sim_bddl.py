"""The BDDL reader and LIBERO's task table: what a written file holds comes back, bad files name their fault."""

import json
import os

import pytest

from geovla_jax.sim import suites
from geovla_jax.sim.tools import bddl, task_table

TEXT = """(define (problem LIBERO_Kitchen_Tabletop_Manipulation)
  (:domain robosuite)
  (:language put the bowl in the drawer and close it)
    (:regions
      (bowl_region
          (:target kitchen_table)
          (:ranges (
              (-0.025 -0.125 0.025 -0.075)
              (0.1 0.2 0.12 0.25)
            )
          )
          (:yaw_rotation (
              (0.0 1.5)
            )
          )
      )
      (cabinet_region
          (:target kitchen_table)
          (:ranges ((0.0 0.3 0.02 0.32)))
      )
      (top_region
          (:target wooden_cabinet_1)
      )
    )
  (:fixtures
    kitchen_table - kitchen_table
    wooden_cabinet_1 - wooden_cabinet
  )
  (:objects
    akita_black_bowl_1 akita_black_bowl_2 - akita_black_bowl
    plate_1 - plate   ; a comment
  )
  (:obj_of_interest
    akita_black_bowl_1
  )
  (:init
    (On akita_black_bowl_1 kitchen_table_bowl_region)
    (On akita_black_bowl_2 plate_1)
    (On wooden_cabinet_1 kitchen_table_cabinet_region)
    (Open wooden_cabinet_1_top_region)
  )
  (:goal
    (And (In akita_black_bowl_1 wooden_cabinet_1_top_region) (And (Close wooden_cabinet_1_top_region)))
  )
)
"""


def test_reader_returns_every_section_of_a_written_file():
    p = bddl.parse(TEXT, "t.bddl")
    assert p.problem == "LIBERO_Kitchen_Tabletop_Manipulation" and p.domain == "robosuite"
    assert p.language == "put the bowl in the drawer and close it"
    assert p.fixtures == {"kitchen_table": "kitchen_table", "wooden_cabinet_1": "wooden_cabinet"}
    assert p.objects == {"akita_black_bowl_1": "akita_black_bowl", "akita_black_bowl_2": "akita_black_bowl",
                         "plate_1": "plate"}
    assert p.regions == {
        "kitchen_table_bowl_region": bddl.Region("bowl_region", "kitchen_table",
                                                 ((-0.025, -0.125, 0.025, -0.075), (0.1, 0.2, 0.12, 0.25)), (0.0, 1.5)),
        "kitchen_table_cabinet_region": bddl.Region("cabinet_region", "kitchen_table", ((0.0, 0.3, 0.02, 0.32),)),
        "wooden_cabinet_1_top_region": bddl.Region("top_region", "wooden_cabinet_1"),
    }
    assert p.obj_of_interest == ("akita_black_bowl_1",)
    assert p.init == (bddl.Atom("on", ("akita_black_bowl_1", "kitchen_table_bowl_region")),
                      bddl.Atom("on", ("akita_black_bowl_2", "plate_1")),
                      bddl.Atom("on", ("wooden_cabinet_1", "kitchen_table_cabinet_region")),
                      bddl.Atom("open", ("wooden_cabinet_1_top_region",)))
    assert p.goal == (bddl.Atom("in", ("akita_black_bowl_1", "wooden_cabinet_1_top_region")),
                      bddl.Atom("close", ("wooden_cabinet_1_top_region",)))      # nested And flattened
    assert p.entity("wooden_cabinet_1_top_region") == ("wooden_cabinet_1", p.regions["wooden_cabinet_1_top_region"])
    assert p.entity("plate_1") == ("plate_1", None)


def _swap(old, new):
    assert old in TEXT
    return TEXT.replace(old, new, 1)


def _line_of(text, needle):
    return text[:text.index(needle)].count("\n") + 1


BAD = {
    "unbalanced close": (_swap("(Open wooden_cabinet_1_top_region)", "(Open wooden_cabinet_1_top_region))"),
                         r"t\.bddl:\d+: unbalanced '\)'"),
    "never closed": (TEXT.rstrip()[:-1], r"t\.bddl:1: '\(' opened here is never closed"),
    "missing objects": (_swap("(:objects", "(:things"), r"unknown section ':things'"),
    "missing goal": (_swap("""  (:goal
    (And (In akita_black_bowl_1 wooden_cabinet_1_top_region) (And (Close wooden_cabinet_1_top_region)))
  )""", ""), r"missing section\(s\) \(:goal \.\.\.\)"),
    "range row of 3": (_swap("(0.0 0.3 0.02 0.32)", "(0.0 0.3 0.02)"),
                       r"region 'cabinet_region' :ranges: a row has 3 values, expected 4 \(x_min y_min x_max y_max\)"),
    "min above max": (_swap("(0.0 0.3 0.02 0.32)", "(0.05 0.3 0.02 0.32)"),
                      r"region 'cabinet_region' :ranges: .* minimum above its maximum"),
    "not a number": (_swap("(0.0 0.3 0.02 0.32)", "(0.0 0.3 abc 0.32)"), r"'abc' is not a number"),
    "unknown name": (_swap("(On akita_black_bowl_2 plate_1)", "(On akita_black_bowl_2 plate_9)"),
                     r":init: \(on akita_black_bowl_2 plate_9\): 'plate_9' is not a declared object"),
    "disjunction": (_swap("(And (In", "(Or (In"), r"\(Or \.\.\.\) is not supported"),
    "arity": (_swap("(Open wooden_cabinet_1_top_region)", "(Open wooden_cabinet_1_top_region plate_1)"),
              r"\(Open \.\.\.\) takes 1 argument\(s\), got 2"),
    "no category": (_swap("plate_1 - plate", "plate_1"), r":objects: \['plate_1'\] have no '- category'"),
    "twice declared": (_swap("plate_1 - plate", "plate_1 akita_black_bowl_1 - plate"),
                       r"'akita_black_bowl_1' is declared twice"),
    "region without target": (_swap("(:target wooden_cabinet_1)", ""), r"region 'top_region' has no \(:target"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_malformed_files_fail_naming_source_line_and_field(case):
    text, pattern = BAD[case]
    with pytest.raises(bddl.BDDLError, match=pattern) as err:
        bddl.parse(text, "t.bddl")
    assert str(err.value).startswith("t.bddl")


def test_errors_give_the_line_of_the_fault():
    text = _swap("(0.0 0.3 0.02 0.32)", "(0.0 0.3 0.02)")
    with pytest.raises(bddl.BDDLError, match=rf"t\.bddl:{_line_of(text, '(0.0 0.3 0.02)')}: "):
        bddl.parse(text, "t.bddl")


def test_instruction_and_scene_follow_libero_file_names():
    assert bddl.instruction_from_name("KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet") == \
        "close the top drawer of the cabinet"
    assert bddl.instruction_from_name("LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket") \
        == "put both the alphabet soup and the tomato sauce in the basket"
    assert bddl.instruction_from_name("open_the_middle_drawer_of_the_cabinet") == "open the middle drawer of the cabinet"
    assert bddl.scene_of("STUDY_SCENE4_pick_up_the_book", "libero_90") == "STUDY_SCENE4"
    assert bddl.scene_of("KITCHEN_SCENE10_x", "libero_90") == "KITCHEN_SCENE10"
    assert bddl.scene_of("turn_on_the_stove", "libero_goal") == "libero_goal"


def _write_package(root, names):
    """A directory laid out like LIBERO's package: one BDDL file per suite and the suite map."""
    for suite, name in names.items():
        d = os.path.join(root, task_table.BDDL_DIR, suite)
        os.makedirs(d, exist_ok=True)
        with open(os.path.join(d, f"{name}.bddl"), "w") as f:
            f.write(TEXT)
    path = os.path.join(root, task_table.SUITE_MAP)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write("import os\nlibero_task_map = " + repr({s: [n] for s, n in names.items()}) + "\n")


def test_table_command_writes_each_task_as_read_from_a_package(tmp_path):
    names = {s: f"KITCHEN_SCENE{i + 1}_put_it_away" for i, s in enumerate(suites.SUITES)}
    names["libero_goal"] = "put_the_bowl_in_the_drawer"
    _write_package(str(tmp_path), names)
    out = tmp_path / "table.json"
    task_table.main([f"--source={tmp_path}", f"--out={out}"])
    text = out.read_text()
    assert len(text.splitlines()) == 5 + 3 * len(names)           # one line per task
    table = suites.load_table(str(out))
    goal = table["libero_goal"][0]
    assert goal["instruction"] == "put the bowl in the drawer" and goal["scene"] == "libero_goal"
    assert table["libero_10"][0]["scene"] == "KITCHEN_SCENE4"
    assert goal["goal"] == [["in", "akita_black_bowl_1", "wooden_cabinet_1_top_region"],
                            ["close", "wooden_cabinet_1_top_region"]]
    assert goal["regions"]["kitchen_table_bowl_region"]["ranges"] == [[-0.025, -0.125, 0.025, -0.075], [0.1, 0.2, 0.12, 0.25]]
    assert goal == task_table.task_record(bddl.parse(TEXT), "libero_goal", 0, names["libero_goal"])


def test_suite_map_must_name_every_suite():
    with pytest.raises(task_table.TableError, match="lacks suite"):
        task_table.suite_order("libero_task_map = {'libero_goal': []}")
    with pytest.raises(task_table.TableError, match="no `libero_task_map"):
        task_table.suite_order("x = 1")


def test_committed_table_holds_libero_suites_in_order_with_resolvable_predicates():
    table = suites.load_table()
    assert {s: len(t) for s, t in table.items()} == {
        "libero_spatial": 10, "libero_object": 10, "libero_goal": 10, "libero_10": 10, "libero_90": 90}
    assert table["libero_spatial"][0]["instruction"] == \
        "pick up the black bowl between the plate and the ramekin and place it on the plate"
    assert table["libero_goal"][0]["instruction"] == "open the middle drawer of the cabinet"
    assert table["libero_10"][0]["scene"] == "LIVING_ROOM_SCENE2"
    for suite, tasks in table.items():
        assert [t["index"] for t in tasks] == list(range(len(tasks)))
        for t in tasks:
            assert t["instruction"] == bddl.instruction_from_name(t["name"])
            names = set(t["objects"]) | set(t["fixtures"]) | set(t["regions"])
            for atom in t["init"] + t["goal"]:
                assert atom[0] in bddl.ARITY and len(atom) == 1 + bddl.ARITY[atom[0]], (t["name"], atom)
                assert all(a in names for a in atom[1:]), (t["name"], atom)


@pytest.mark.skipif(not os.environ.get("LIBERO_WHEEL"), reason="set LIBERO_WHEEL=hf_libero-0.1.4-py3-none-any.whl")
def test_committed_table_equals_the_table_built_from_libero_files():
    built = task_table.build(os.environ["LIBERO_WHEEL"])
    assert json.loads(task_table.dumps(built))["suites"] == suites.load_table()
