"""Dispersion campaigns: thousands of closed-loop cases on Ray, results in DuckDB, robustness maps."""
