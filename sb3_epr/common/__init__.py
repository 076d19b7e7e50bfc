"""Pieces that know nothing of EPR's training loop: history buffers, the rolling window, the bonus, encoders."""
