"""Editing a face: mask-guided geometry edits (paper Sec. 3.4) and photo inversion with pivotal tuning."""
