"""``python tests/slow_instrument.py ARGS...`` is ``tasai ARGS...`` with a simulated TAS that takes real time per
count (``TASAI_TEST_COUNT_S`` seconds, default 0.4): a run then really waits for its instrument, inside the
in-process bus, and a test can signal it there.  The measurements are the simulated TAS's own, unchanged."""
from __future__ import annotations

import os
import sys
import time

from tasai_plugins.instruments import simulated_tas

_measure = simulated_tas.SimulatedTAS.measure


def _slow_measure(self, request):
    time.sleep(float(os.environ.get("TASAI_TEST_COUNT_S", "0.4")))
    return _measure(self, request)


simulated_tas.SimulatedTAS.measure = _slow_measure

if __name__ == "__main__":
    from tasai.cli import main
    raise SystemExit(main(sys.argv[1:]))
