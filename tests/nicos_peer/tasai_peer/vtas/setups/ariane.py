# NICOS's own ARIANE scan commands (qaiscan, qaigrid, from nicos_mlz/panda) for the tasai test peer: with the
# experiment's ariane_host pointing at `tasai ariane serve`, tasai chooses every point of a qaiscan.
description = 'tasai test peer: the ARIANE scan commands'
group = 'optional'

includes = ['tas']

modules = ['nicos_mlz.panda.ariane_commands']
