"""The processes' warm-ups load every compiled kernel a run uses before its first frame.

With a cold numba cache a kernel first used in the middle of a lockstep run compiles there
(seconds of CPU) and the world misses its deadline, so the run no longer repeats. Checked
in a fresh interpreter (kernels compiled by other tests would hide a gap): after the
world's and the devices' warm-ups, a real optical-link run (flash frames rendered by the
world and detected by the sun sensor) adds no signature to any numba dispatcher.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import json
import sys

from numba.core.dispatcher import Dispatcher

import devices.flash_optics
import devices.sunsensor_optics
import envsim.kernels
import envsim.render.camera
import envsim.render.flashes
import envsim.render.sunsensor
from devices.process import warm_up_logic
from hil.inprocess import InProcessBench
from hil.scenario import load

MODULES = (devices.flash_optics, devices.sunsensor_optics, envsim.kernels,
           envsim.render.camera, envsim.render.flashes, envsim.render.sunsensor)


def compiled():
    return {f"{m.__name__}.{name}": len(obj.signatures) for m in MODULES
            for name, obj in vars(m).items() if isinstance(obj, Dispatcher)}


bench = InProcessBench(load(sys.argv[1], ["run.duration_s=4"]))
bench.world.warm_up()
for devs in bench.devices:
    for dev in devs.values():
        warm_up_logic(dev)
before = compiled()
bench.run()
after = compiled()
print(json.dumps({
    "new": sorted(k for k in after if after[k] != before.get(k, 0)),
    "flash_records": bench.devices[0]["sunsensor"].flash_records,
}))
"""


def test_no_kernel_compiles_during_a_flash_run() -> None:
    out = subprocess.run([sys.executable, "-c", SCRIPT, "scenarios/optical-link.toml"],
                         cwd=ROOT, capture_output=True, text=True, timeout=600, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["flash_records"] > 10  # the flash path ran: frames rendered and detected
    assert result["new"] == [], f"compiled during the run, not in a warm-up: {result['new']}"
