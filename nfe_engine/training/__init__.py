"""Training of the shipped networks: the base generator (stage 1), the NeRFFaceEditing fine-tuning (stage 2) and the
face parser Theta; `configs` holds their settings."""
