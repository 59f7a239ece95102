"""The paper's pages from committed runs (`python -m experiments.paper`): numbers (the paper's
own, transcribed), layout (each table and figure, and the queue's order), cells (what the runs
hold per cell), queue (pending jobs and their GPU-hours by the campaign planner), page (the
markdown, PNGs and paper.json)."""
