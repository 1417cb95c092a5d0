"""The install-time warm-up compiles what the studies then run.

A numba kernel gains a signature per argument types it is called with, whether it
compiles them or loads them from the disk cache. After :func:`warm_up`, a run of a
preset must call no kernel with types the warm-up did not (else the first such study
after an install compiles for seconds: measured 20 s for the mpc presets). The check
runs in a fresh interpreter, so that no other test's calls hide a gap.
"""

from __future__ import annotations

import json
import subprocess
import sys

_CHECK = """
import dataclasses, json, sys
import numba.core.dispatcher
from studies.config import load_study
from studies.runs import RunSpec, execute_run
from studies.warmup import warm_up

PACKAGES = ("nss", "estimators", "control", "plant", "studies")

def signatures():
    out = {}
    for name, module in list(sys.modules.items()):
        if module is None or name.split(".")[0] not in PACKAGES:
            continue
        for attr, value in vars(module).items():
            if isinstance(value, numba.core.dispatcher.Dispatcher):
                out[f"{name}.{attr}"] = [str(s) for s in value.signatures]
    return out

warm_up()
before = signatures()
for preset in sys.argv[1:]:
    study = load_study(preset)[0]
    short = dataclasses.replace(study.with_runs(1), steps=12)
    execute_run(RunSpec(short, min(1, len(study.conditions) - 1), 0))  # not the warm-up's
after = signatures()
print(json.dumps({k: sorted(set(v) - set(before.get(k, []))) for k, v in after.items()
                  if set(v) - set(before.get(k, []))}))
"""


def test_preset_runs_call_only_kernels_the_warm_up_compiled() -> None:
    # another condition than the warm-up's, every row: filters, stop rules, the mpc;
    # over the nominal model and the parametric one with the shift and the body offset;
    # an open-loop study with the Bayes reference and the bank
    presets = ["mpc-default", "mpc-parametric", "joint-safety", "joint"]
    out = subprocess.run(
        [sys.executable, "-c", _CHECK, *presets], capture_output=True, text=True, check=True
    )
    assert json.loads(out.stdout.strip().splitlines()[-1]) == {}
