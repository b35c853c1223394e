"""Simulated ID/OOD benchmark on robosuite/MuJoCo with ground-truth relevance masks (paper Section 4).

Importing this package is light: robosuite and MuJoCo are imported inside the functions that need them
(:func:`afp.sim.backend.import_robosuite`), so ``afp sim tasks`` answers without starting a simulator.
"""
