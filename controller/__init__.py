"""powerbeam controller library (imports only ``protocol``): the controllers (none, SPGD, centroid, the AI
controller in ``controller/ai/``), their registry, the Zernike control space, the controller core and service.

The in-process loop and the CLI are the application's (``powerbeam.loop``, ``powerbeam.cli``).
"""
