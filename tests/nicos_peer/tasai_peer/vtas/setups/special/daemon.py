import hashlib
import json
import os

_spec = json.load(open(os.environ['TASAI_PEER_SPEC']))

description = 'tasai test peer: execution daemon'
group = 'special'

devices = dict(
    Auth = device('nicos.services.daemon.auth.list.Authenticator',
        hashing = 'sha1',
        passwd = [(_spec['user'], hashlib.sha1(_spec['password'].encode()).hexdigest(), 'admin')],
    ),
    Daemon = device('nicos.services.daemon.NicosDaemon',
        authenticators = ['Auth'],
        loglevel = 'info',
        server = _spec['daemon'],
        autosimulate = False,
    ),
)
