"""Verification of jaxdem against closed-form and benchmark references.

:mod:`jaxdem.verify.theory` holds the reference results (numpy/scipy only, SI
units): effective properties, Hertz impact, the Chung & Ooi (2011) particle-impact
benchmarks, rigid-body impulse theory with Coulomb friction, and JKR adhesion.
"""
