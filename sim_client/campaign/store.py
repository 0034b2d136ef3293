"""The results database: one DuckDB file, one row per case and allocator, written as results arrive.

Table ``runs`` (key ``(case_id, allocator)``):

- what ran: ``case_id``, ``allocator``, ``campaign``, ``status`` (``ok`` | ``failed``), ``error`` (the traceback's
  tail of a failed run);
- the case's parameters, one column each (:class:`~.cases.Case`: ``vehicle``, ``vehicle_digest``, ``duration_s``,
  ``seed``, ``zeta``, ``omega_n_{wing,tail,body}_rad_s``, ``failure_surface``, ``failure_kind``, ``failure_time_s``,
  ``lock_position_deg`` (NULL with ``locked``: in place), ``loss_fraction``, ``effectiveness_error``,
  ``model_zeta_error``, ``model_omega_n_error``, ``delay_steps``), the drawn ``effectiveness_factors`` (DOUBLE[])
  and ``params_json`` (the canonical JSON the id hashes);
- the metrics (:data:`~.flight.METRIC_COLUMNS`: ``pitch_mse``, ``pitch_max_err``, ``roll_mse``, ``roll_max_err``,
  ``yaw_mse``, ``yaw_max_err`` in rad/s and (rad/s)², ``unstable``, ``unstable_time_s``, ``compute_p50_ms``,
  ``compute_p99_ms``, ``call_p50_ms``, ``call_p99_ms``, ``steps``, ``run_wall_s``), then a column for every other
  scalar of the report (added when first seen: ``solver_*``, ``saturation_*``, chatter metrics, ...), and
  ``report_json``;
- how it ran: ``wall_s`` (the task, building the allocator included), ``package_version``, ``host``, ``pid``,
  ``finished_at`` (UTC).

Each row is its own transaction, committed before the next result is taken, so a campaign killed at any moment
keeps every run it had stored. Table ``campaign_starts`` logs each start of a campaign on this database.
"""
from __future__ import annotations

import typing
from dataclasses import fields
from datetime import datetime, timezone
from pathlib import Path

import duckdb

from .cases import Case
from .flight import METRIC_COLUMNS

__all__ = ["ResultStore", "BASE_COLUMNS"]

_CASE_TYPES = {"float": "DOUBLE", "int": "BIGINT", "str": "VARCHAR"}


def _case_columns() -> list[tuple[str, str]]:
    hints = typing.get_type_hints(Case)
    out = []
    for f in fields(Case):
        base = next(t for t in typing.get_args(hints[f.name]) or (hints[f.name],) if t is not type(None))
        out.append((f.name, _CASE_TYPES[base.__name__]))
    return out


_METRIC_TYPES = {"unstable": "BOOLEAN", "steps": "BIGINT"}
BASE_COLUMNS: list[tuple[str, str]] = [
    ("case_id", "VARCHAR NOT NULL"), ("allocator", "VARCHAR NOT NULL"), ("campaign", "VARCHAR"),
    ("status", "VARCHAR NOT NULL"), ("error", "VARCHAR"),
    *_case_columns(), ("effectiveness_factors", "DOUBLE[]"), ("params_json", "VARCHAR"),
    *((c, _METRIC_TYPES.get(c, "DOUBLE")) for c in METRIC_COLUMNS.values()),
    ("wall_s", "DOUBLE"), ("package_version", "VARCHAR"), ("host", "VARCHAR"), ("pid", "BIGINT"),
    ("finished_at", "TIMESTAMP"), ("report_json", "VARCHAR"),
]


def _sql_type(value) -> str | None:
    """The column type for a new metric first seen with ``value`` (None: cannot tell yet)."""
    if isinstance(value, bool):
        return "BOOLEAN"
    if isinstance(value, (int, float)):
        return "DOUBLE"      # counts and percentiles alike: a later float never meets an integer column
    if isinstance(value, str):
        return "VARCHAR"
    return None


def _quote(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


class ResultStore:
    """The campaign's DuckDB database at ``path`` (created with its table if new)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.con = duckdb.connect(str(self.path))
        columns = ", ".join(f"{_quote(n)} {t}" for n, t in BASE_COLUMNS)
        self.con.execute(f"CREATE TABLE IF NOT EXISTS runs ({columns}, PRIMARY KEY (case_id, allocator))")
        self.con.execute("CREATE TABLE IF NOT EXISTS campaign_starts (campaign VARCHAR, source VARCHAR, "
                         "started_at TIMESTAMP, package_version VARCHAR, planned BIGINT, to_run BIGINT)")
        self._columns = {row[0] for row in self.query_tuples("SELECT column_name FROM information_schema.columns "
                                                             "WHERE table_name = 'runs'")}

    def close(self) -> None:
        self.con.close()

    def __enter__(self) -> "ResultStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- reading ---------------------------------------------------------------------------------------------
    def query_tuples(self, sql: str, params=None) -> list[tuple]:
        return self.con.execute(sql, params or []).fetchall()

    def query(self, sql: str, params=None) -> list[dict]:
        """Rows of a query as dicts (column name -> value)."""
        result = self.con.execute(sql, params or [])
        names = [d[0] for d in result.description]
        return [dict(zip(names, row)) for row in result.fetchall()]

    def stored_keys(self) -> set[tuple[str, str]]:
        """The (case_id, allocator) pairs already stored, failed ones included."""
        return set(self.query_tuples("SELECT case_id, allocator FROM runs"))

    def count(self) -> int:
        return self.query_tuples("SELECT count(*) FROM runs")[0][0]

    # ---- writing ---------------------------------------------------------------------------------------------
    def add(self, row: dict) -> None:
        """Store one run (its own transaction). A scalar of a kind not seen before gets a column of its own."""
        for name, value in row.items():
            if name not in self._columns and (sql_type := _sql_type(value)) is not None:
                self.con.execute(f"ALTER TABLE runs ADD COLUMN IF NOT EXISTS {_quote(name)} {sql_type}")
                self._columns.add(name)
        names = [n for n in row if n in self._columns]
        self.con.execute(f"INSERT INTO runs ({', '.join(map(_quote, names))}) VALUES ({', '.join('?' * len(names))})",
                         [row[n] for n in names])

    def log_start(self, campaign: str, source: str, version: str, planned: int, to_run: int) -> None:
        self.con.execute("INSERT INTO campaign_starts VALUES (?, ?, ?, ?, ?, ?)",
                         [campaign, source, datetime.now(timezone.utc).replace(tzinfo=None), version, planned,
                          to_run])

    def delete_failed(self, keys: set[tuple[str, str]]) -> int:
        """Drop the failed rows among ``keys`` (to run them again); how many were dropped."""
        failed = [k for k in self.query_tuples("SELECT case_id, allocator FROM runs WHERE status = 'failed'")
                  if k in keys]
        for case_id, allocator in failed:
            self.con.execute("DELETE FROM runs WHERE case_id = ? AND allocator = ?", [case_id, allocator])
        return len(failed)

    # ---- the plan: the runs of the campaign file as it is now ------------------------------------------------
    def set_plan(self, keys: list[tuple[str, str]]) -> None:
        """Make the temporary view ``plan_runs``: the stored rows of these (case_id, allocator) pairs only."""
        self.con.execute("CREATE OR REPLACE TEMP TABLE plan (case_id VARCHAR, allocator VARCHAR)")
        if keys:
            self.con.execute("INSERT INTO plan SELECT unnest(?), unnest(?)",
                             [[k[0] for k in keys], [k[1] for k in keys]])
        self.con.execute("CREATE OR REPLACE TEMP VIEW plan_runs AS "
                         "SELECT runs.* FROM runs JOIN plan USING (case_id, allocator)")

    def export_parquet(self, path: str | Path) -> Path:
        """Write the plan's rows (``plan_runs``) to a Parquet file."""
        path = Path(path)
        literal = "'" + str(path).replace("'", "''") + "'"
        self.con.execute(f"COPY (SELECT * FROM plan_runs ORDER BY case_id, allocator) TO {literal} (FORMAT parquet)")
        return path
