"""Score the tracker against ground truth, benchmark it and reproduce the paper's figures."""
