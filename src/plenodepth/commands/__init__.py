"""Sub-commands of the ``plenodepth`` CLI, one module each."""
