"""The paper's evidence, run on the benchmark of sim_tasks.py with the recipe of acvla.py.

    python -m experiments.ablate       Table 2: every recipe row trained and evaluated alike
    python -m experiments.views        Table 3: a policy evaluated with one camera black
    python -m experiments.probe        Figure 5: the action head's attention per token group
    python -m experiments.swap         does the place follow the words? (instruction swap)
    python -m experiments.align_score  the aligner's cuts against the simulator's labels
    python -m experiments.pictures     README's figures as SVG
    python -m experiments.bench        speed of the model, a training step and an evaluation
    python -m experiments.table2       Table 2 gathered from models trained in several runs
    python -m experiments.paired       a trial against the default on the same seeds

Each imports acvla and sim_tasks; nothing in them imports this folder.
"""
