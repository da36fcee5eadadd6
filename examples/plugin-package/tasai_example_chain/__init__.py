"""Example tasai plugins (a template for a third-party distribution).

* :mod:`tasai_example_chain.backend` registers the forward backend ``chain`` (model ``fm_chain``);
* :mod:`tasai_example_chain.driver` registers the instrument driver ``box_tas``.

Both import tasai only from :mod:`tasai.api`, the public plugin API.
"""
__version__ = "0.1.0"
