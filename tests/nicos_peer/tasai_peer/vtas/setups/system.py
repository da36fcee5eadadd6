# The tasai test peer's system setup: cache address and data root come from the peer spec
# (a JSON file named by TASAI_PEER_SPEC, written by the pytest fixture for each run).
import json
import os

_spec = json.load(open(os.environ['TASAI_PEER_SPEC']))

description = 'tasai test peer: system'
group = 'lowlevel'

sysconfig = dict(
    cache = _spec['cache'],
    instrument = None,
    experiment = 'Exp',
    datasinks = ['filesink', 'holdsink', 'dmnsink'],
    notifiers = [],
)

modules = ['nicos.commands.standard']

devices = dict(
    Sample = device('nicos.devices.tas.TASSample',
        description = 'sample',
    ),
    # PANDA's experiment device when the spec names an ARIANE planner (it carries ``ariane_host``, which
    # NICOS's qaiscan reads); the plain one otherwise
    Exp = device(_spec.get('experiment', 'nicos.devices.experiment.Experiment'),
        description = 'experiment',
        dataroot = _spec['dataroot'],
        sample = 'Sample',
        forcescandata = True,
        errorbehavior = 'abort',
        **({'ariane_host': _spec['ariane_host']} if _spec.get('ariane_host') else {}),
    ),
    filesink = device('nicos.devices.datasinks.AsciiScanfileSink'),
    holdsink = device('tasai_peer.vtas.devices.HoldSink',
        statedir = _spec['statedir'],
    ),
    dmnsink = device('nicos.devices.datasinks.DaemonSink'),
)

startupcode = '''
from nicos.core import SIMULATION
if not Exp.proposal and Exp._mode != SIMULATION:
    try:
        SetMode('master')
    except Exception:
        pass
    else:
        NewExperiment('p0', 'tasai NICOS test peer')
'''
