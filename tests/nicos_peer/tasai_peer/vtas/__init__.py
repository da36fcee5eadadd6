"""NICOS instrument ``tasai_peer.vtas``: the virtual TAS the tasai NICOS tests drive (test peer only)."""
