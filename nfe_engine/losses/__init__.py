"""Losses of the NeRFFaceEditing fine-tuning (paper Sec. 3.3)."""
