"""Video tracking (paper section 3.2): affine Lucas-Kanade and rank-constrained flow."""
