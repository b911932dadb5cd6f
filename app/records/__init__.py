"""Flight records, their summaries, the plots and the ground truth's verdicts."""
