"""Harnesses that measure microfit: ``microfit bench`` and ``microfit stress`` (public face).

They ship with the package because the ``microfit`` command delegates ``bench`` and
``stress`` to them (an installed user runs them without a checkout), but they are not part of
the library: nothing in the core package imports ``microfit.tools`` and ``import microfit``
stays without it (``tests/house/test_house.py`` checks both). What they use of the library is its
public names (the house test's rule on private imports covers them).

Public names
------------
:mod:`microfit.tools.bench`
    its ``__all__``: ``run_bench``, ``main``, ``add_arguments``, ``default_matrix``,
    ``quick_matrix``, ``pareto_front``, ``pareto_by_problem``, ``write_outputs``,
    ``skip_table``, ``import_table``, ``load_baseline``, ``DEFAULT``.
:mod:`microfit.tools.stress`
    its ``__all__``: ``run_stress``, ``main``, ``add_arguments``, ``format_report``,
    ``judge_fit``, ``truth_table``, ``canonical_truth``, ``jsonable``, ``SECTIONS``,
    ``FALSE_SE``.
:mod:`microfit.tools.progress`
    ``Progress``, the harnesses' shared progress bar.

Everything else (the underscore modules of ``bench/`` and ``stress/``) is the harnesses' own.
"""
