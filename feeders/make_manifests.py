"""Write the feeder manifests ``feeders/<name>.toml`` from the upstream DSS files.

Run once after changing the upstream data (``python feeders/make_manifests.py``); the
manifests are committed. For every load of the circuit it lists one PV inverter, its
phase and its nearest three-phase bus (``node``, from the feeder graph,
``derbench.grid.topology``; ``--nodes`` rewrites only these in the existing manifests). Regulators with an active RegControl are solved once with controls on, at a
representative operating point — every PV producing ``PV_SHARE`` of its load's nominal kW,
the derived profiles' mean sun — then their taps are frozen (``set ControlMode=OFF``) at the
solved positions, which the manifest records, with the states the solve left the switched
capacitors in (IEEE 8500's CapControls). (Solved without PV, the IEEE 8500 regulators
boost by up to 10 % and the feeder goes beyond 1.2 pu once the PV is on.) A feeder's
``pv_size`` (peak PV per unit of load kW, default 1) scales that PV and is written to its
manifest: IEEE 8500 has 0.35, docs/model.md section 2 says why.
"""

from __future__ import annotations

import re
import sys
from dataclasses import replace
from pathlib import Path

import opendssdirect

HERE = Path(__file__).resolve().parent

FEEDERS = {
    "ieee13": dict(
        title="IEEE 13-node test feeder (EPRI OpenDSS model; regulator taps frozen at the base case)",
        master="electricdss-tst/13Bus/IEEE13Nodeckt.dss",
        bus_coords="electricdss-tst/13Bus/IEEE13Node_BusXY.csv",
        voltage="ln",
        exclude=["sourcebus"],
        source_pu=None,
    ),
    "ieee37": dict(
        title="IEEE 37-node test feeder, PyCIGAR variant (3-wire delta; a time-controlled three-phase regulator, or fixed taps)",
        master="pycigar/ieee37busdata/ieee37.dss",
        bus_coords="electricdss-tst/37Bus/IEEE37_BusXY.csv",
        voltage="ln",  # PyCIGAR reads node-to-ground magnitudes (pycigar-audit.md, item 1)
        exclude=["sourcebus"],
        source_pu=1.02,  # PyCIGAR's slack setting (model-facts.md, "Data and feeders")
    ),
    "ieee123": dict(
        title="IEEE 123-node test feeder (EPRI OpenDSS model; taps at the published positions)",
        master="electricdss-tst/123Bus/IEEE123Master.dss",
        bus_coords="electricdss-tst/123Bus/BusCoords.dat",
        voltage="ln",
        exclude=["150"],
        source_pu=None,
        # Run_IEEE123Bus.DSS, second part: taps fixed to the published values.
        taps={"reg1a": 7, "reg2a": -1, "reg3a": 0, "reg3c": -1, "reg4a": 8, "reg4b": 1, "reg4c": 5},
    ),
    "ieee8500": dict(
        title="IEEE 8500-node test feeder, balanced loads (EPRI OpenDSS model; controls frozen at the base case)",
        master="electricdss-tst/8500-Node/Master.dss",
        bus_coords="electricdss-tst/8500-Node/Buscoords.dss",
        voltage="ln",
        exclude=["sourcebus"],
        source_pu=None,
        # At 1 its Volt-VAR loop oscillates with no attack (docs/model.md, section 2, IEEE 8500).
        pv_size=0.35,
    ),
}

# PyCIGAR's regulator circuits (ceds-cigar pycigar/data/ieee37busdata_regulator_attack/
# ieee37{,_b,_c}.dss): the open-delta regulator replaced by a three-phase wye regulator whose
# RegControl senses 799r.1, .2 or .3 in ControlMode=Time; the settings its scenario kernel
# writes from that folder's misc_inputs.csv (tap 16, tap delay 30 s, max tap change 16).
REGULATOR_CONTROL = {
    "ieee37": [
        'transformer = "reg2"',
        'bus = "799r"',
        "vreg = 138.0",
        "band = 2.0",
        "ptratio = 20.0",
        "delay_s = 15.0",
        "tap_delay_s = 30.0",
        "tap = 16",
        "max_tap_change = 16",
        'phases = ["a", "b", "c"]',
        "commands = [",
        '    "Transformer.reg1a.enabled=false",',
        '    "Transformer.reg1c.enabled=false",',
        '    "RegControl.creg1a.enabled=false",',
        '    "RegControl.creg1c.enabled=false",',
        '    "Line.Jumper.enabled=false",',
        '    "New Transformer.reg2 phases=3 XHL=0.01 kVAs=[2500 2500] Buses=[799.1.2.3 799r.1.2.3] '
        'kVs=[2.77128129 2.77128129] %LoadLoss=0.01",',
        "]",
    ],
}

TAP_STEP = 0.00625
PHASE = {1: "a", 2: "b", 3: "c"}
PV_SHARE = 0.9  # mean of the derived PV shapes over the 4 h profile


def _bus(spec: str) -> tuple[str, list[int]]:
    name, *nodes = spec.lower().split(".")
    return name, [int(n) for n in nodes if n != "0"]


def _split_phase_letter(load: str) -> str:
    """Phase of a split-phase secondary load, from the 8500 feeder's naming (``...B0`` -> b)."""
    m = re.search(r"([abc])\d*$", load.lower())
    if not m:
        raise ValueError(f"cannot tell the primary phase of split-phase load {load!r}")
    return m.group(1)


def manifest_text(name: str, spec: dict) -> str:
    ctx = opendssdirect.NewContext()
    ctx.Basic.AllowChangeDir(False)
    ctx.Text.Command(f'compile "{HERE / spec["master"]}"')
    taps = dict(spec.get("taps", {}))
    pv_size = spec.get("pv_size", 1.0)
    cap_states = []
    if taps:
        for tr, steps in taps.items():
            ctx.Transformers.Name(tr)
            ctx.Transformers.Wdg(2)
            ctx.Transformers.Tap(1 + TAP_STEP * steps)
    else:
        ctx.Text.Command("set maxiterations=50")
        ctx.Text.Command("set maxcontroliter=200")
        names = ctx.Loads.AllNames()
        for n in names:  # temporary PV at its mean output, as derbench places it
            ctx.Loads.Name(n)
            conn = "delta" if ctx.Loads.IsDelta() else "wye"
            ctx.Text.Command(
                f"New Load.tmp_pv_{n} Bus1={ctx.CktElement.BusNames()[0]} Phases={ctx.Loads.Phases()} "
                f"Conn={conn} Model=1 kV={ctx.Loads.kV()} kW={-PV_SHARE * pv_size * ctx.Loads.kW()} kvar=0"
            )
        ctx.Solution.Solve()  # controls act: regulators and capacitors settle
        if not ctx.Solution.Converged():
            raise RuntimeError(f"{name}: the controlled base case does not converge")
        i = ctx.RegControls.First()
        while i:
            tr = ctx.RegControls.Transformer().lower()
            ctx.Transformers.Name(tr)
            ctx.Transformers.Wdg(ctx.RegControls.Winding())
            taps[tr] = round((ctx.Transformers.Tap() - 1.0) / TAP_STEP)
            i = ctx.RegControls.Next()
        # ControlMode=OFF would leave every capacitor at its file's state (all in), not the
        # state the taps were solved with: record the switched ones.
        i = ctx.CapControls.First()
        while i:
            cap = ctx.CapControls.Capacitor().lower()
            ctx.Capacitors.Name(cap)
            cap_states.append(f"Capacitor.{cap}.states=[{ctx.Capacitors.States()[0]}]")
            i = ctx.CapControls.Next()
    regs = []
    for tr, steps in taps.items():
        ctx.Transformers.Name(tr)
        bus, nodes = _bus(ctx.CktElement.BusNames()[0])
        phase = PHASE.get(nodes[0], "a") if nodes else "abc"
        regs.append((tr, phase, steps))

    lines = [
        f"# derbench feeder manifest, written by feeders/make_manifests.py from {spec['master']}",
        f'name = "{name}"',
        f'title = "{spec["title"]}"',
        f'master = "{spec["master"]}"',
        f'bus_coords = "{spec["bus_coords"]}"',
        f'voltage = "{spec["voltage"]}"  # monitored voltages: "ll" line-to-line, "ln" line-to-neutral',
        'sensing = "mean"  # inverters sense the mean node-to-ground magnitude of their terminals (PyCIGAR)',
        "exclude_buses = [" + ", ".join(f'"{b}"' for b in spec["exclude"]) + "]",
    ]
    if spec["source_pu"] is not None:
        lines.append(f"source_pu = {spec['source_pu']}")
    if pv_size != 1.0:
        lines.append(f"pv_size = {pv_size}  # peak PV per unit of the load's nominal kW (docs/model.md, section 2)")
    # Freeze regulator and capacitor controls: taps and capacitors are fixed inside an episode.
    lines.append("commands = [" + ", ".join(f'"{c}"' for c in ["set ControlMode=OFF", *cap_states]) + "]")
    lines.append("")
    if name in REGULATOR_CONTROL:
        lines += [
            "# The regulator derbench's tap control moves by default (regulator='control'); the",
            "# [[regulators]] below are the fixed-tap variant (regulator='fixed').",
            "[regulator_control]", *REGULATOR_CONTROL[name], "",
        ]
    for tr, phase, steps in regs:
        lines += ["[[regulators]]", f'transformer = "{tr}"', "winding = 2", f'phase = "{phase}"', f"tap = {steps}", ""]
    i = ctx.Loads.First()
    while i:
        if ctx.Loads.Name().startswith("tmp_pv_"):
            i = ctx.Loads.Next()
            continue
        bus, nodes = _bus(ctx.CktElement.BusNames()[0])
        phases = ctx.Loads.Phases()
        if phases >= 3:
            phase = "abc"
        elif phases == 2 and not ctx.Loads.IsDelta():
            phase = _split_phase_letter(ctx.Loads.Name())  # split-phase secondary (IEEE 8500)
        else:
            phase = PHASE[nodes[0]] if nodes else "abc"
        lines += ["[[inverters]]", f'load = "{ctx.Loads.Name()}"', f'phase = "{phase}"', ""]
        i = ctx.Loads.Next()
    return "\n".join(lines)


def with_nodes(text: str, nodes: list[str]) -> str:
    """``text`` with ``node = "..."`` after the phase of each ``[[inverters]]`` entry, in order."""
    out, k, in_inverter = [], 0, False
    for line in text.splitlines():
        if line.startswith("["):
            in_inverter = line.strip() == "[[inverters]]"
        if in_inverter and line.startswith("node = "):
            continue
        out.append(line)
        if in_inverter and line.startswith("phase = "):
            out.append(f'node = "{nodes[k]}"')
            k += 1
    if k != len(nodes):
        raise ValueError(f"{k} inverter entries for {len(nodes)} nodes")
    return "\n".join(out) + ("\n" if text.endswith("\n") else "")


def write_nodes(name: str) -> None:
    """Rewrite the nearest three-phase nodes of ``feeders/<name>.toml`` from its feeder graph."""
    from derbench.grid.feeder import Feeder
    from derbench.grid.manifest import load_manifest

    path = HERE / f"{name}.toml"
    manifest = load_manifest(path)
    bare = replace(manifest, inverters=tuple(replace(i, node=None) for i in manifest.inverters))
    path.write_text(with_nodes(path.read_text(), Feeder(bare).inverter_node))
    print(f"wrote the nearest three-phase nodes of feeders/{name}.toml")


def main() -> None:
    for name, spec in FEEDERS.items():
        if "--nodes" not in sys.argv[1:]:
            text = manifest_text(name, spec)
            (HERE / f"{name}.toml").write_text(text)
            print(f"wrote feeders/{name}.toml ({text.count('[[inverters]]')} inverters)")
        write_nodes(name)


if __name__ == "__main__":
    main()
