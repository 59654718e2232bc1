"""``python -m icg_lightning.bench``: the bench (speed and memory records), run as
``python -m icg_lightning.speed`` is.

The records land in ``experiments/results/bench.md`` (one Markdown block per run) and in
``speed.json`` in the run folder; see :mod:`icg_lightning.speed` for what is measured. The
module is run as ``__main__`` (``runpy``) rather than imported, because Hydra locates
``conf/`` from the module that runs as the program.
"""

import runpy

if __name__ == "__main__":
    runpy.run_module("icg_lightning.speed", run_name="__main__", alter_sys=True)
