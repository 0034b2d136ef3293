"""The allocator (``docs/design.md`` §2, §4, §6): pure algorithms (``allocation``), the public API
(``allocator``), the deadline-monitored step path (``monitor``, ``packets``), the transports and the daemon."""
import mpca.schemas  # noqa: F401  (first: one BLAS thread, before numpy loads)
