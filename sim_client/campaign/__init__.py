"""Dispersion campaigns: thousands of closed-loop cases on Ray, results in DuckDB, robustness maps (``mpca-campaign``).

The functional core is pure and deterministic:

- ``spec``: campaign files (TOML, checked like scenario files), the dispersion axes;
- ``cases``: expansion of a campaign into cases (grid × seeded random samples), canonical parameters, stable ids,
  the truth scenario and the allocator's model vehicle of a case;
- ``perturb``: the allocator-link wrappers for an effectiveness error and a command delay;
- ``flight``: one case flown by one allocator in-process (``report.run_case``), and its result row.

The imperative shell is thin: ``execute`` (Ray), ``store`` (DuckDB), ``driver`` (plan, skip what is stored, run,
store as results arrive), ``progress``, ``summary``, ``report`` (matplotlib, Markdown) and ``cli``.
"""
