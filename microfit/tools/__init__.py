"""Harnesses that measure microfit: ``microfit bench`` and ``microfit stress``.

They live beside the library, not in it: nothing in the core package imports
``microfit.tools`` (a test checks it), and the harnesses use the library only through its
public names. :mod:`microfit.tools.progress` is their shared progress bar.
"""
