#!/usr/bin/env python3
"""Write the project's EDS files of real drives (drivers/eds/<name>.eds) from drivers/eds/rtdrive.eds.

Each file is rtdrive.eds edited by the facts in docs/drives.md ("What each profile assumes"): objects
the vendor's published dictionary lacks are removed, access types, PDO mappability, defaults and
limits changed, vendor objects added. Only the objects the controller touches are described; the
vendors' own files hold many more. Run after changing a fact:

    .venv/bin/python tools/make_eds.py
"""

from __future__ import annotations

import configparser
import sys
from pathlib import Path

EDS_DIR = Path(__file__).resolve().parents[1] / "drivers" / "eds"

# (index, sub or None for a VAR / whole object) -> {key: value}; None removes
Edit = dict[tuple[int, int | None], dict[str, str] | None]


def _var(name: str, dtype: str, access: str, default: str, pdo: str = "0", **limits: str) -> dict[str, str]:
    d = {"ParameterName": name, "ObjectType": "0x7", "DataType": dtype, "AccessType": access,
         "DefaultValue": default, "PDOMapping": pdo}
    d.update(limits)
    return d


GUARDING: Edit = {
    (0x100C, None): _var("Guard time", "0x0006", "rw", "0"),
    (0x100D, None): _var("Life time factor", "0x0005", "rw", "0"),
}

DRIVES: dict[str, dict[str, object]] = {
    "epos4": {
        "info": {"VendorName": "maxon motor ag", "VendorNumber": "0x000000FB", "ProductName": "EPOS4",
                 "Description": "maxon EPOS4 (project EDS: objects the controller uses)"},
        "edits": {
            (0x1006, None): None, (0x1007, None): None, (0x1019, None): None,
            (0x1400, 5): None, (0x1401, 5): None,
            (0x1016, 3): None, (0x1016, 4): None,
            (0x6072, None): None, (0x6073, None): None, (0x607C, None): None,
            (0x608F, None): None, (0x6091, None): None, (0x6092, None): None,
            (0x6076, None): {"AccessType": "rw", "DefaultValue": "500000"},
            (0x60C2, 1): {"AccessType": "rww", "LowLimit": "0", "HighLimit": "100"},
            (0x1800, 1): {"DefaultValue": "$NODEID+0x40000180"},
            (0x1801, 1): {"DefaultValue": "$NODEID+0xC0000280"},
            (0x6502, None): {"DefaultValue": "0x000003A5"},
            (0x3000, None): {"ParameterName": "Axis configuration", "ObjectType": "0x9", "SubNumber": "2"},
            (0x3000, 0): _var("Highest sub-index supported", "0x0005", "ro", "5"),
            (0x3000, 5): _var("Main sensor resolution", "0x0007", "ro", "8000"),
            (0x3001, None): {"ParameterName": "Motor data", "ObjectType": "0x9", "SubNumber": "3"},
            (0x3001, 0): _var("Highest sub-index supported", "0x0005", "ro", "2"),
            (0x3001, 1): _var("Nominal current", "0x0007", "rw", "3000", LowLimit="1"),
            (0x3001, 2): _var("Output current limit", "0x0007", "rw", "6000", LowLimit="1"),
        },
    },
    "elmo_gold": {
        "info": {"VendorName": "Elmo Motion Control", "VendorNumber": "0x0000009A",
                 "ProductName": "Gold servo drive",
                 "Description": "Elmo Gold (project EDS: objects the controller uses)"},
        "edits": {
            (0x1000, None): {"DefaultValue": "0x00000192"},
            (0x1007, None): None, (0x1019, None): None, (0x1400, 5): None, (0x1401, 5): None,
            (0x1016, 3): None, (0x1016, 4): None,
            (0x1016, 1): {"HighLimit": "65535"}, (0x1016, 2): {"HighLimit": "65535"},
            (0x603F, None): {"PDOMapping": "0"},
            (0x6076, None): {"AccessType": "rw"},
            (0x6502, None): {"DefaultValue": "0x000003A5"},
            **GUARDING,
        },
    },
    "ipos": {
        "info": {"VendorName": "Technosoft", "VendorNumber": "0x000001A3", "ProductName": "iPOS",
                 "Description": "Technosoft iPOS (project EDS: objects the controller uses)"},
        "edits": {
            (0x1000, None): {"DefaultValue": "0x00060192"},
            (0x1007, None): None, (0x1019, None): None, (0x1016, None): None,
            (0x1400, 5): None, (0x1401, 5): None,
            (0x603F, None): None, (0x6072, None): None, (0x6073, None): None, (0x6076, None): None,
            (0x6075, None): None, (0x608F, None): None, (0x6091, None): None, (0x6092, None): None,
            (0x6007, None): {"AccessType": "rww"}, (0x607C, None): {"AccessType": "rww"},
            (0x60C2, 1): {"AccessType": "rww"},
            (0x6502, None): {"DefaultValue": "0x001F0265"},
            (0x6093, None): {"ParameterName": "Position factor", "ObjectType": "0x8", "SubNumber": "3"},
            (0x6093, 0): _var("Highest sub-index supported", "0x0005", "ro", "2"),
            (0x6093, 1): _var("Numerator", "0x0007", "rw", "1", LowLimit="1"),
            (0x6093, 2): _var("Divisor", "0x0007", "rw", "1", LowLimit="1"),
            **GUARDING,
        },
    },
    "ingenia": {
        "info": {"VendorName": "Ingenia Motion Control", "VendorNumber": "0x0000029C",
                 "ProductName": "emcl servo drive",
                 "Description": "Ingenia emcl (project EDS: objects the controller uses)"},
        "edits": {
            (0x1019, None): None, (0x1016, None): None, (0x1400, 5): None, (0x1401, 5): None,
            (0x6007, None): None, (0x605A, None): None,
            (0x6072, None): {"AccessType": "rww"}, (0x6073, None): {"AccessType": "rww"},
            (0x6076, None): {"AccessType": "rww"},
            (0x1800, 1): {"DefaultValue": "$NODEID+0x40000180"},
            (0x1801, 1): {"DefaultValue": "$NODEID+0xC0000280"},
            (0x6502, None): {"DefaultValue": "0x000303EF"},
            **GUARDING,
        },
    },
}


def _section(index: int, sub: int | None) -> str:
    return f"{index:04X}" if sub is None else f"{index:04X}sub{sub:X}"


def build(name: str, spec: dict[str, object]) -> str:
    src = configparser.RawConfigParser()
    src.optionxform = str  # type: ignore[assignment, method-assign]
    src.read(EDS_DIR / "rtdrive.eds", encoding="ascii")
    info = spec["info"]
    assert isinstance(info, dict)
    src["FileInfo"]["FileName"] = f"{name}.eds"
    src["FileInfo"]["Description"] = info.pop("Description")
    for k, v in info.items():
        src["DeviceInfo"][k] = v
    src["DeviceInfo"]["OrderCode"] = name
    src["DeviceInfo"]["ProductNumber"] = "0x00000000"
    edits = spec["edits"]
    assert isinstance(edits, dict)
    for (index, sub), change in edits.items():
        sec = _section(index, sub)
        if change is None:
            if sub is None:
                for s in [s for s in src.sections() if s.upper().startswith(f"{index:04X}")]:
                    src.remove_section(s)
            elif src.has_section(sec):
                src.remove_section(sec)
            continue
        if not src.has_section(sec):
            src.add_section(sec)
        for k, v in change.items():
            src[sec][k] = v
    # SubNumber and the object lists follow the edits
    objects = sorted({int(s[:4], 16) for s in src.sections() if len(s) >= 4 and s[:4].isalnum()
                      and all(c in "0123456789ABCDEF" for c in s[:4].upper())})
    for index in objects:
        top = f"{index:04X}"
        subs = [s for s in src.sections() if s.upper().startswith(top + "SUB")]
        if subs and src.has_section(top):
            src[top]["SubNumber"] = str(len(subs))
    mandatory = [i for i in objects if i in (0x1000, 0x1001, 0x1018)]
    manufacturer = [i for i in objects if 0x2000 <= i < 0x6000]
    optional = [i for i in objects if i not in mandatory and i not in manufacturer]
    for sec, items in (("MandatoryObjects", mandatory), ("OptionalObjects", optional),
                       ("ManufacturerObjects", manufacturer)):
        src.remove_section(sec)
        src.add_section(sec)
        src[sec]["SupportedObjects"] = str(len(items))
        for n, i in enumerate(items, 1):
            src[sec][str(n)] = f"0x{i:04X}"
    out = [f"; Electronic data sheet written by rtcontrol (tools/make_eds.py) for the {name} profile.",
           "; Not the vendor's file: only the objects the controller touches, from the facts in",
           "; docs/drives.md. Use the vendor's EDS/DCF of your firmware on a real robot (bus.toml).", ""]
    head = ["FileInfo", "DeviceInfo", "DummyUsage", "MandatoryObjects", "OptionalObjects",
            "ManufacturerObjects"]
    order = head + [f"{i:04X}" for i in objects]
    for top in order:
        secs = [top] if top in head else [s for s in src.sections()
                                         if s.upper() == top or s.upper().startswith(top + "SUB")]
        if top not in head:
            secs.sort(key=lambda s: (len(s) > 4, int(s[7:], 16) if len(s) > 7 else -1))
        for s in secs:
            if not src.has_section(s):
                continue
            out.append(f"[{s}]")
            out.extend(f"{k}={v}" for k, v in src[s].items())
            out.append("")
    return "\n".join(out)


def main(argv: list[str]) -> int:
    for name, spec in DRIVES.items():
        text = build(name, {k: (dict(v) if isinstance(v, dict) else v) for k, v in spec.items()})
        (EDS_DIR / f"{name}.eds").write_text(text, encoding="ascii")
        print(f"wrote {EDS_DIR / (name + '.eds')}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
