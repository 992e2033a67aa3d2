"""The dfvo application shell: CLI, dataset readers, offline runner, trajectory files, plots.

Imports point inward: ``service`` uses ``models`` and ``dfvo_core``, never the other way round.
"""
