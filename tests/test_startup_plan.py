"""The start-up plan from EDS + profile + config: optional objects skipped with their reason,
mandatory ones refused in one line before any write, abort codes handled each on its own terms.

Pure plan tests use rtdrive.eds with objects deleted; the refusals and abort codes run against the
emulator impersonating a profile whose EDS was edited the same way (virtual bus, real SDO)."""

from __future__ import annotations

import configparser
import itertools
from pathlib import Path

import can
import canopen
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtcontrol.config import load_config_dir
from rtcontrol.drivers.config import NodeDrive
from rtcontrol.drivers.emulator import Emulator, EmulatorConfig
from rtcontrol.drivers.master import DriveMaster, StartupError
from rtcontrol.drivers.profile import EDS_DIR, load_profile
from rtcontrol.drivers.startup_plan import (
    PlanError,
    build_plan,
    check_eds,
    read_key,
    required_reads,
    sync_counter_for,
)

ROOT = Path(__file__).resolve().parents[1]
APP = load_config_dir(ROOT / "configs")
RTDRIVE = load_profile("rtdrive")
_channel = itertools.count()


def rtdrive_od(*remove: tuple[int, int | None]) -> canopen.objectdictionary.ObjectDictionary:
    od = canopen.import_od(str(EDS_DIR / "rtdrive.eds"), 1)
    for index, sub in remove:
        if sub is None:
            del od[index]
        else:
            rec = od[index]
            var = rec[sub]
            del rec.subindices[sub]
            del rec.names[var.name]
    return od


def readings(od, profile, *, modes: int = 0x200) -> dict[str, int]:
    """What a correctly commissioned drive answers, from robot.toml (not from the code under test)."""
    d = APP.robot.drive
    inc = d.encoder_lines * d.encoder_quadrature
    values = {
        (0x6502, 0): modes, (0x6076, 0): round(d.rated_torque_motor * 1000),
        (0x608F, 1): inc, (0x608F, 2): 1, (0x6091, 1): round(d.gear_ratio), (0x6091, 2): 1,
        (0x6092, 1): round(inc * d.gear_ratio), (0x6092, 2): 1,
    }
    return {read_key(i, s): values[(i, s)] for i, s, _ in required_reads(od, profile)}


def plan_for(od, profile=RTDRIVE, **kw):
    check_eds(1, od, profile)
    counter = sync_counter_for([od], [profile], APP.bus)
    return build_plan(1, 0, od, profile, APP.bus, APP.robot, readings(od, profile, **kw), counter)


# --- optional objects: skipped, each with its reason ----------------------------------------------------
OPTIONAL = [
    ((0x1006, None), 0x1006, 0), ((0x1007, None), 0x1007, 0), ((0x1019, None), 0x1019, 0),
    ((0x60C2, None), 0x60C2, 0), ((0x1017, None), 0x1017, 0), ((0x6007, None), 0x6007, 0),
    ((0x605A, None), 0x605A, 0), ((0x6072, None), 0x6072, 0), ((0x6073, None), 0x6073, 0),
    ((0x6076, None), 0x6076, 0), ((0x607C, None), 0x607C, 0), ((0x603F, None), 0x603F, 0),
    ((0x1016, None), 0x1016, 1), ((0x1400, 5), 0x1400, 5), ((0x608F, None), 0x608F, 0),
]


@pytest.mark.parametrize("remove, index, sub", OPTIONAL, ids=[f"0x{o[1]:04X}" for o in OPTIONAL])
def test_missing_optional_object_is_skipped_with_its_reason(remove, index, sub):
    def used(plan, od):
        read = {i for i, _, _ in required_reads(od, RTDRIVE)}
        mapped = {w.value >> 16 for w in plan.writes if 0x1600 <= w.index < 0x1C00 and w.sub}
        return index in read or index in mapped or any(w.index == index for w in plan.writes)

    full = plan_for(rtdrive_od())
    assert used(full, rtdrive_od()), "neither written, mapped nor read when present"
    plan = plan_for(rtdrive_od(remove))
    skips = [s for s in plan.steps if s.action == "skip" and (s.index, s.sub) == (index, sub)]
    assert len(skips) == 1 and len(skips[0].why) > 10, [s.describe() for s in plan.steps]
    written = {(s.index, s.sub) for s in plan.writes}
    assert not any(i == index and (remove[1] is None or s == sub) for i, s in written)
    if remove[1] is None:
        assert not used(plan, rtdrive_od(remove))
    assert any(line.strip().startswith(f"skip  0x{index:04X}:{sub:02X}") for line in plan.lines())


def test_without_0x1019_the_sync_carries_no_counter():
    od = rtdrive_od((0x1019, None))
    assert sync_counter_for([rtdrive_od(), od], [RTDRIVE, RTDRIVE], APP.bus) == 0
    assert sync_counter_for([rtdrive_od(), rtdrive_od()], [RTDRIVE, RTDRIVE], APP.bus) == \
        APP.bus.sync_counter_overflow
    epos4 = load_profile("epos4")
    assert sync_counter_for([rtdrive_od(), canopen.import_od(str(epos4.eds), 2)],
                            [RTDRIVE, epos4], APP.bus) == 0
    # another drive without a counter: 0x1019 = 0 is written where it exists (after 0x1006 = 0)
    plan = build_plan(1, 0, rtdrive_od(), RTDRIVE, APP.bus, APP.robot,
                      readings(rtdrive_od(), RTDRIVE), 0)
    sync = [(s.index, s.value) for s in plan.writes if s.index in (0x1006, 0x1019)]
    assert sync == [(0x1006, 0), (0x1019, 0), (0x1006, APP.bus.period_us)]


# --- mandatory objects: refused in one line, naming node and object ---------------------------------------
MANDATORY = [0x6040, 0x6041, 0x6064, 0x6071, 0x6502]


@pytest.mark.parametrize("index", MANDATORY, ids=[f"0x{i:04X}" for i in MANDATORY])
def test_missing_mandatory_object_is_refused(index):
    with pytest.raises(PlanError) as err:
        check_eds(3, rtdrive_od((index, None)), RTDRIVE)
    text = str(err.value)
    assert "\n" not in text and text.startswith(f"node 3, object 0x{index:04X}:00")


def test_no_cst_in_0x6502_is_refused():
    with pytest.raises(PlanError) as err:
        plan_for(rtdrive_od(), modes=0x000000A5)       # pp, pv, hm, csp but no CST
    assert (err.value.index, "bit 9") == (0x6502, "bit 9") and "bit 9" in str(err.value)


def test_no_supervision_is_refused_unless_waived(tmp_path):
    od = rtdrive_od((0x1016, None), (0x1400, 5))
    with pytest.raises(PlanError) as err:
        check_eds(2, od, RTDRIVE)
    text = str(err.value)
    assert "\n" not in text and text.startswith("node 2:") and "no drive-side supervision" in text
    waived = _profile(tmp_path, "waived", "rtdrive.eds",
                      'methods = []\nwaive = "test rig without motors"')
    plan = plan_for(od, waived)
    assert plan.supervision == [] and any("waived" in w and "test rig" in w for w in plan.warnings)


def test_refused_heartbeat_falls_back_to_guarding():
    elmo = load_profile("elmo_gold")
    od = canopen.import_od(str(elmo.eds), 1)
    plan = plan_for(od, elmo, modes=0x3A5)
    hb = next(s for s in plan.writes if (s.index, s.sub) == (0x1016, 1))
    assert "HighLimit 65535" in hb.why
    assert [(f.index, f.value) for f in hb.fallback] == [(0x100C, 20), (0x100D, 5)]
    assert not plan.post_start      # the producer stays on unless guarding is really used


@settings(max_examples=40, deadline=None)
@given(st.sets(st.sampled_from(sorted(rtdrive_od().indices)), max_size=12))
def test_plan_writes_only_what_the_eds_has(removed):
    """Whatever objects an EDS lacks: either one-line refusal naming the node, or a plan whose
    every write targets an object of that EDS."""
    od = rtdrive_od(*[(i, None) for i in removed])
    try:
        plan = plan_for(od)
    except PlanError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("node 1")
        return
    for step in plan.writes + [f for w in plan.writes for f in w.fallback]:
        assert step.index in od, step.describe()


# --- against the emulator: refusal before any write, abort codes --------------------------------------
def _eds_without(tmp_path: Path, name: str, remove=(), change=None) -> Path:
    src = configparser.RawConfigParser()
    src.optionxform = str  # type: ignore[assignment, method-assign]
    src.read(EDS_DIR / "rtdrive.eds", encoding="ascii")
    for index in remove:
        for sec in [s for s in src.sections() if s.upper().startswith(f"{index:04X}")]:
            src.remove_section(sec)
    for sec, values in (change or {}).items():
        for k, v in values.items():
            src[sec][k] = v
    path = tmp_path / f"{name}.eds"
    with path.open("w", encoding="ascii") as f:
        src.write(f, space_around_delimiters=False)
    return path


def _profile(tmp_path: Path, name: str, eds: str, supervision: str = 'methods = ["heartbeat", "rpdo_timer"]'):
    text = RTDRIVE.path.read_text()
    text = text.replace('eds = "rtdrive.eds"', f'eds = "{eds}"')
    text = text.replace('methods = ["heartbeat", "rpdo_timer"]   # 0x1016 consumer of the controller\'s '
                        'heartbeat + 0x1400:05', supervision)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return load_profile(str(path))


def _start(tmp_path: Path, profile_path: Path, master_eds: str = ""):
    channel = f"plan-{next(_channel)}"
    emu = Emulator(APP.robot, EmulatorConfig(profile=str(profile_path), channel=channel),
                   lambda: can.Bus(interface="virtual", channel=channel))
    emu.start()
    bus_cfg = APP.bus.with_profile(str(profile_path))
    if master_eds:
        from dataclasses import replace

        bus_cfg = replace(bus_cfg, drives=tuple(NodeDrive(n, str(profile_path), master_eds)
                                                for n in bus_cfg.node_ids))
    from dataclasses import replace as _r

    bus_cfg = _r(bus_cfg, channel=channel)
    bus = can.Bus(interface="virtual", channel=channel)
    return emu, DriveMaster(bus, bus_cfg, APP.robot), bus


@pytest.mark.parametrize("index", [*MANDATORY, "no-cst"], ids=[*(f"0x{i:04X}" for i in MANDATORY), "no-CST"])
def test_emulator_refusal_before_any_write(tmp_path, index):
    if index == "no-cst":
        eds = _eds_without(tmp_path, "broken", change={"6502": {"DefaultValue": "0x000000A5"}})
        named = 0x6502
    else:
        eds = _eds_without(tmp_path, "broken", remove=[index])
        named = index
    _profile(tmp_path, "broken", eds.name)
    emu, master, bus = _start(tmp_path, tmp_path / "broken.toml")
    try:
        with pytest.raises(StartupError) as err:
            master.startup()
        text = str(err.value)
        assert "\n" not in text and text.startswith(f"node 1, object 0x{named:04X}:00"), text
        assert emu.sdo_writes == 0
        for d in emu.drives:                # nothing stored: the dictionary is its defaults
            assert d.node.data_store == {}
    finally:
        master._stop_notifier()
        bus.shutdown()
        emu.stop()


def test_read_only_object_is_verified_instead(tmp_path):
    eds = _eds_without(tmp_path, "ro", change={"6072": {"AccessType": "ro"}})
    _profile(tmp_path, "ro", eds.name)
    emu, master, bus = _start(tmp_path, tmp_path / "ro.toml")
    try:
        report = master.startup()           # 0x6072 is read-only with 1000 = what bus.toml wants
        assert all(d.value(0x6072) == 1000 for d in emu.drives)
        assert report.readback[1]["0x6072:00"] == 1000
    finally:
        master.shutdown()
        bus.shutdown()
        emu.stop()


def test_read_only_object_with_another_value(tmp_path):
    """A read-only supervision reaction that is not the wanted one refuses start-up; a read-only
    limit with another value is left as it is, with a warning (the controller clamps anyway)."""
    eds = _eds_without(tmp_path, "ro2", change={"6007": {"AccessType": "ro", "DefaultValue": "0"}})
    _profile(tmp_path, "ro2", eds.name)
    emu, master, bus = _start(tmp_path, tmp_path / "ro2.toml")
    try:
        with pytest.raises(StartupError) as err:
            master.startup()
        assert (err.value.node, err.value.index) == (1, 0x6007)
        assert "read-only with 0x0" in str(err.value)
    finally:
        master.shutdown()
        bus.shutdown()
        emu.stop()
    eds = _eds_without(tmp_path, "ro3", change={"6072": {"AccessType": "ro", "DefaultValue": "900"}})
    _profile(tmp_path, "ro3", eds.name)
    emu, master, bus = _start(tmp_path, tmp_path / "ro3.toml")
    try:
        report = master.startup()
        assert sum("0x6072:00 is read-only with 0x384" in w for w in report.warnings) == 4
    finally:
        master.shutdown()
        bus.shutdown()
        emu.stop()


def test_object_absent_on_the_drive_though_in_the_eds_is_skipped(tmp_path):
    """The master's EDS lists 0x1007; the drive (emulator) lacks it: abort 0x06020000 -> skipped."""
    eds = _eds_without(tmp_path, "no1007", remove=[0x1007])
    _profile(tmp_path, "no1007", eds.name)
    emu, master, bus = _start(tmp_path, tmp_path / "no1007.toml", master_eds=str(EDS_DIR / "rtdrive.eds"))
    try:
        report = master.startup()
        assert all("0x1007:00" in report.unsupported[n] for n in (1, 2, 3, 4))
        assert sum("0x1007:00 refused as absent" in w for w in report.warnings) == 4
    finally:
        master.shutdown()
        bus.shutdown()
        emu.stop()
