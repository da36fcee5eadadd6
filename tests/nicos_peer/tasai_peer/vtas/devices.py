"""Devices of the tasai test peer (they run inside the NICOS daemon, in the peer's own environment).

* ``OracleDetector`` - a TAS detector whose counts come from tasai's simulated physics of the config's
  hidden truth: at the end of each count it sends the read-back (h, k, l, E) of the TAS device and the
  count time to the *oracle* (a unix socket served by the test process, which holds the truth and draws
  Poisson counts) and stores the answer as ``[t, mon, ctr]``.  This is the instrument side, so it may read
  the truth; the tasai driver under test only sees what NICOS reports.
* ``HoldSink`` - a data sink that does nothing unless the test asks it to hold the daemon at a chosen
  moment (a file ``hold`` in the peer's state directory), so a kill -9 can land exactly there:
  ``hold = "count"``  the detector stays busy (a count that never completes),
  ``hold = "reply"``  the scan file is complete but the request has not returned yet.
  While holding, it writes ``held`` so the test knows the moment has come.
"""
import json
import os
import socket
import time
from time import monotonic as currenttime

from nicos.core import Override, Param, status
from nicos.core.constants import SCAN
from nicos.core.data import DataSink, DataSinkHandler
from nicos.devices.tas.virtual import VirtualTasDetector


def _hold(statedir, what):
    path = os.path.join(statedir, 'hold')
    try:
        with open(path) as f:
            want = f.read().strip()
    except OSError:
        return False
    if want != what:
        return False
    with open(os.path.join(statedir, 'held'), 'w') as f:
        f.write(what)
    return True


class OracleDetector(VirtualTasDetector):
    parameters = {
        'oracle': Param('Unix socket of the physics oracle', type=str, mandatory=True),
        'statedir': Param('Peer state directory (test hooks)', type=str, mandatory=True),
        'monrate': Param('Monitor counts per second', type=float, default=1000.0, settable=True),
    }

    def doStatus(self, maxage=0):
        if self._counting_started and _hold(self.statedir, 'count'):
            return status.BUSY, 'counting (held by the test)'
        return VirtualTasDetector.doStatus(self, maxage)

    def _ask(self, query):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(30)
        try:
            s.connect(self.oracle)
            s.sendall((json.dumps(query) + '\n').encode())
            buf = b''
            while not buf.endswith(b'\n'):
                chunk = s.recv(65536)
                if not chunk:
                    break
                buf += chunk
        finally:
            s.close()
        ans = json.loads(buf.decode())
        if 'error' in ans:
            raise RuntimeError('oracle: %s' % ans['error'])
        return ans

    def _simulate(self):
        h, k, l, E = (float(x) for x in self._attached_tas.read(0))
        if 't' in self._lastpreset:
            t = float(self._lastpreset['t'])
            mon = int(round(t * self.monrate))
        elif 'mon' in self._lastpreset:
            mon = int(self._lastpreset['mon'])
            t = mon / self.monrate
        else:
            t, mon = 1.0, int(self.monrate)
        ans = self._ask({'h': h, 'k': k, 'l': l, 'E': E, 't': t})
        self._counting_started = 0
        self._lastresult = [t, mon, int(ans['counts'])]

    def doEstimateTime(self, elapsed):
        if 't' in self._lastpreset:
            return float(self._lastpreset['t']) - elapsed
        if 'mon' in self._lastpreset:
            return float(self._lastpreset['mon']) / self.monrate - elapsed
        return None


class HoldSinkHandler(DataSinkHandler):
    def end(self):
        if _hold(self.sink.statedir, 'reply'):
            while os.path.exists(os.path.join(self.sink.statedir, 'hold')):
                time.sleep(0.05)


class HoldSink(DataSink):
    parameters = {
        'statedir': Param('Peer state directory (test hooks)', type=str, mandatory=True),
    }
    parameter_overrides = {
        'settypes': Override(default=[SCAN]),   # hold after the scan file is complete, not after the point
    }
    handlerclass = HoldSinkHandler
