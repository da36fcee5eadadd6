description = 'tasai test peer: startup'
group = 'lowlevel'
includes = ['system']
