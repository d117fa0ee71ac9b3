"""``tapjump paper``: the paper's comparison with and without jumps, run, analysed and reported."""
