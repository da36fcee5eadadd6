import json
import os

_spec = json.load(open(os.environ['TASAI_PEER_SPEC']))

description = 'tasai test peer: cache server (in memory)'
group = 'special'

devices = dict(
    DB = device('nicos.services.cache.database.MemoryCacheDatabase',
        loglevel = 'info',
    ),
    Server = device('nicos.services.cache.server.CacheServer',
        db = 'DB',
        server = _spec['cache'],
        loglevel = 'info',
    ),
)
