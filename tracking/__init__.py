"""Find dark bead circles in confocal tap sequences, measure 3D centres and link them across taps."""
