"""The ctypes mirrors of the C structs and status codes, against the C itself.

Python restates every struct it hands to C (`ctypes.Structure`) and every status table it reads
back. Nothing but this test ties the two: a field added, moved or retyped on one side only would
be read at the wrong offset, silently. For each mirror the C compiler checks, field by field, the
offset and the size that ctypes computed (`_Static_assert` on `offsetof`/`sizeof`, in a file that
includes the generated header or the runtime's C source), and the struct's whole size. A field
missing in C fails to compile, with its name in the message. Types are not compared beyond
their size (a double and a pointer are both 8 bytes here). The status tables are checked
against the codes the headers define, name by name.
"""

from __future__ import annotations

import ctypes
import re
import subprocess

import pytest

from safecoop.codegen import build
from safecoop.codegen.paths import GENERATED_DIR, REPO_ROOT
from safecoop.runtime import estimation, library, locomotion, mpc, quiet_ticks, wbc
from safecoop.runtime.backends import a1_udp, mujoco_backend
from safecoop.runtime.stacks import team_tick

ROBOTS = ("a1", "go1", "go2")
RUNTIME = REPO_ROOT / "runtime"

# (ctypes mirror, C type, the file that defines it)
MIRRORS = [
    *((wbc.WbcIO, f"safecoop_{r}_wbc_io", GENERATED_DIR / f"safecoop_{r}.h") for r in ROBOTS),
    *((estimation._KfIO, f"safecoop_{r}_kf_io", GENERATED_DIR / f"safecoop_{r}.h") for r in ROBOTS),
    *((locomotion.LegsState, f"safecoop_{r}_legs", GENERATED_DIR / f"safecoop_{r}.h") for r in ROBOTS),
    (library.TickIO, "safecoop_planner_tick_io", GENERATED_DIR / "safecoop_planner.h"),
    (mpc.MpcIO, "safecoop_srb_mpc_io", GENERATED_DIR / "safecoop_srb.h"),
    (mujoco_backend._MujocoIO, "sc_mujoco_io", RUNTIME / "backends" / "mujoco_io.c"),
    (quiet_ticks._Quiet, "sc_quiet", RUNTIME / "quiet_ticks.c"),
    (team_tick._Robot, "sc_robot", RUNTIME / "stacks" / "team_tick.c"),
    (team_tick._Team, "sc_team", RUNTIME / "stacks" / "team_tick.c"),
    (a1_udp._Layout, "sc_layout", RUNTIME / "backends" / "a1_link.c"),
    (a1_udp._Config, "sc_config", RUNTIME / "backends" / "a1_link.c"),
    (a1_udp._State, "sc_state", RUNTIME / "backends" / "a1_link.c"),
    (a1_udp._Status, "sc_status", RUNTIME / "backends" / "a1_link.c"),
]


# ctypes fields that span several C members: (C type, field) → the first member. The span's
# size is checked by the next field's offset (a1_udp reads sc_state's 50 doubles as one array).
SPANS = {("sc_state", "values"): "quaternion"}


def layout_assertions(mirror: type[ctypes.Structure], c_type: str) -> list[str]:
    """C11 static assertions of `mirror`'s ctypes layout against `c_type`."""
    lines = [f'_Static_assert(sizeof({c_type}) == {ctypes.sizeof(mirror)}, '
             f'"{c_type}: sizeof is not {ctypes.sizeof(mirror)} as in {mirror.__name__}");']
    for name, *_ in mirror._fields_:
        field = getattr(mirror, name)
        span = SPANS.get((c_type, name))
        name = span or name.removesuffix("_")  # `lambda_`: a Python keyword
        lines.append(f'_Static_assert(offsetof({c_type}, {name}) == {field.offset}, '
                     f'"{c_type}.{name}: offset is not {field.offset} as in {mirror.__name__}");')
        if span:
            continue
        lines.append(f'_Static_assert(sizeof((({c_type} *)0)->{name}) == {field.size}, '
                     f'"{c_type}.{name}: size is not {field.size} as in {mirror.__name__}");')
    return lines


def check_layouts(mirrors, tmp_path) -> list[str]:
    """Compile (syntax only) one file per defining source with every mirror's assertions; the
    compiler's messages of the files that failed."""
    by_source: dict = {}
    for mirror, c_type, source in mirrors:
        by_source.setdefault(source, []).extend(layout_assertions(mirror, c_type))
    failures = []
    for k, (source, lines) in enumerate(by_source.items()):
        check = tmp_path / f"layout_{k}.c"
        check.write_text("#include <stddef.h>\n" f'#include "{source}"\n' + "\n".join(lines) + "\n")
        proc = subprocess.run([build.compiler(), "-fsyntax-only", "-std=gnu11", "-pthread", str(check)],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            failures.append(proc.stderr)
    return failures


def test_every_ctypes_mirror_has_the_layout_of_its_c_struct(tmp_path):
    assert check_layouts(MIRRORS, tmp_path) == []


def test_a_mirror_out_of_step_with_its_struct_is_caught(tmp_path):
    """The check can fail: two fields of the filter's IO swapped, and one field renamed."""
    fields = list(estimation._KfIO._fields_)
    fields[6], fields[7] = fields[7], fields[6]  # dt and stance_foot_height, both doubles
    swapped = type("SwappedKfIO", (ctypes.Structure,), {"_fields_": fields})
    renamed = type("RenamedKfIO", (ctypes.Structure,),
                   {"_fields_": [("gyro_bias_rate" if n == "gyro_bias_gain" else n, t) for n, t in estimation._KfIO._fields_]})
    header = GENERATED_DIR / "safecoop_a1.h"
    failures = check_layouts([(swapped, "safecoop_a1_kf_io", header)], tmp_path)
    assert len(failures) == 1 and "safecoop_a1_kf_io.dt: offset is not 56 as in SwappedKfIO" in failures[0]
    failures = check_layouts([(renamed, "safecoop_a1_kf_io", header)], tmp_path)
    assert len(failures) == 1 and "gyro_bias_rate" in failures[0]
    # a runtime C source's struct, one member widened (the whole size stays 416 by padding):
    # the member's size and the next member's offset are caught
    fields = [(n, ctypes.c_uint64 if n == "tick" else t) for n, t in a1_udp._State._fields_]
    widened = type("WidenedState", (ctypes.Structure,), {"_fields_": fields})
    failures = check_layouts([(widened, "sc_state", RUNTIME / "backends" / "a1_link.c")], tmp_path)
    assert len(failures) == 1 and "sc_state.tick: size is not 8 as in WidenedState" in failures[0]
    assert "sc_state.level: offset is not 408 as in WidenedState" in failures[0]


def _codes(header, prefix: str, after: str = "") -> dict[int, str]:
    """{value: NAME lower-cased} of the `<prefix>NAME` codes in `header` (#define or enum), in
    the paragraph that starts at `after` (default: anywhere)."""
    text = header.read_text()
    if after:
        text = text[text.index(after):].split("\n\n")[0]
    found = re.findall(rf"\b{prefix}(\w+)(?: = | )(\d+)\b", text)
    codes = {int(v): name.lower() for name, v in found}
    assert len(codes) == len(found), f"{header.name}: two {prefix}* codes share a value: {found}"
    return codes


@pytest.mark.parametrize("table, header, prefix, after", [
    *((wbc.GeneratedWbcTick.STATUS, f"safecoop_{r}.h", f"SAFECOOP_{r.upper()}_WBC_", "") for r in ROBOTS),
    (team_tick.TeamTick.STATUS, "safecoop_a1.h", "SAFECOOP_A1_WBC_", ""),  # the team tick's WBC codes
    (mpc.GeneratedMpcTick.STATUS, "safecoop_srb.h", "SAFECOOP_SRB_MPC_", ""),
    (library.PlannerTick.STATUS, "safecoop_planner.h", "SAFECOOP_PLANNER_", "/* Statuses of safecoop_planner_tick"),
])
def test_status_tables_name_the_c_codes_in_order(table, header, prefix, after):
    codes = _codes(GENERATED_DIR / header, prefix, after)
    names = {v: n.removeprefix("qp_") for v, n in codes.items()}  # the planner's QP_SOLVED, …
    assert sorted(names) == list(range(len(table))), (header, names, table)
    assert [s.replace(" ", "_") for s in table] == [names[v] for v in range(len(table))]
