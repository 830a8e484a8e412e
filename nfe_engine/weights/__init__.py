"""The weights shipped inside the package (safetensors), trained here by `scripts/train_default_model.sh`."""

from pathlib import Path

_HERE = Path(__file__).parent
DEFAULT_MODEL = _HERE / "default.safetensors"  # the disentangled generator `--model default` loads
DEFAULT_BASE = _HERE / "default_base.safetensors"  # its stage-1 base generator (what `nfe eval` compares with)
PARSER = _HERE / "parser.safetensors"  # the face parser Theta
TEACHER = _HERE / "teacher.safetensors"  # Theta tuned to the base's images: stage 2's cross-entropy teacher
