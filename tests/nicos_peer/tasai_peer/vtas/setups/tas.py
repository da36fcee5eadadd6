# The tasai test peer's virtual TAS, derived from NICOS's demo ``tas`` setup: VirtualMotors with speeds
# and absolute limits, PG(002) monochromator and analyser, constant kf.  Geometry, speeds and limits come
# from the peer spec (TASAI_PEER_SPEC), which the fixture derives from the tasai config under test.
import json
import os

_spec = json.load(open(os.environ['TASAI_PEER_SPEC']))
_m = _spec['motors']

description = 'tasai test peer: virtual triple-axis spectrometer'
group = 'basic'

modules = ['nicos.commands.tas']

sysconfig = dict(
    instrument = 'tas',
)

def _motor(name, desc):
    return device('nicos.devices.generic.VirtualMotor',
        description = desc,
        abslimits = tuple(_m[name]['limits']),
        unit = 'deg',
        speed = _m[name]['speed'],
        precision = 0.001,
    )

devices = dict(
    tas = device('nicos.devices.tas.TAS',
        description = 'virtual triple-axis spectrometer',
        instrument = 'VTAS',
        responsible = '',
        operators = ['tasai'],
        facility = 'tasai test peer',
        energytransferunit = 'meV',
        scatteringsense = tuple(_spec['senses']),
        axiscoupling = False,
        psi360 = False,               # sample rotation in -180..180, like tasai's a3
        collimation = ' '.join('%g' % c for c in _spec['hcol']),
        cell = 'Sample',
        phi = 'stt',
        psi = 'sth',
        mono = 'mono',
        ana = 'ana',
        alpha = None,
        scanmode = _spec['scanmode'],
        scanconstant = _spec['scanconstant'],
    ),
    mono = device('nicos.devices.tas.Monochromator',
        description = 'monochromator wavevector',
        unit = 'A-1', material = 'PG', reflection = (0, 0, 2), dvalue = _spec['mono_d'],
        theta = 'mth', twotheta = 'mtt', focush = None, focusv = None,
        abslimits = (0.1, 10), crystalside = _spec['senses'][0],
    ),
    ana = device('nicos.devices.tas.Monochromator',
        description = 'analyser wavevector',
        unit = 'A-1', material = 'PG', reflection = (0, 0, 2), dvalue = _spec['ana_d'],
        theta = 'ath', twotheta = 'att', focush = None, focusv = None,
        abslimits = (0.1, 10), crystalside = _spec['senses'][2],
    ),
    mth = _motor('mth', 'monochromator rocking angle (a1)'),
    mtt = _motor('mtt', 'monochromator scattering angle (a2)'),
    sth = _motor('sth', 'sample rotation (a3)'),
    stt = _motor('stt', 'sample scattering angle (a4)'),
    ath = _motor('ath', 'analyser rocking angle (a5)'),
    att = _motor('att', 'analyser scattering angle (a6)'),
    det = device('tasai_peer.vtas.devices.OracleDetector',
        description = 'counts from the simulated physics of the hidden truth (test peer only)',
        tas = 'tas',
        oracle = _spec['oracle'],
        statedir = _spec['statedir'],
        realtime = True,
    ),
)

startupcode = '''
Sample.lattice = %r
Sample.angles = %r
Sample.orient1 = %r
Sample.orient2 = %r
Sample.psi0 = %r
SetDetectors(det)
if abs(mth()) < 1e-6:  # a fresh cache: put the spectrometer at the config's start point, instantly
    _speeds = [m.speed for m in (mth, mtt, sth, stt, ath, att)]
    for m in (mth, mtt, sth, stt, ath, att):
        m.speed = 0
    tas(*%r)
    for m, v in zip((mth, mtt, sth, stt, ath, att), _speeds):
        m.speed = v
''' % (tuple(_spec['lattice'][:3]), tuple(_spec['lattice'][3:]), tuple(_spec['orient1']), tuple(_spec['orient2']),
       _spec['psi0'], tuple(_spec['start']))
