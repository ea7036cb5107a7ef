"""Why ``torch.load`` refused a file, said without torch's advice to load it unsafely (checkpoints, predictions)."""
from __future__ import annotations

import re

# torch's advice in its load errors: re-running with weights_only=False or allow-listing globals runs the file's code
_UNSAFE_ADVICE = re.compile(r"weights_only[`'\"]?\s*(set to|=)\s*[`'\"]?False|safe_globals|file an issue|"
                            r"trusted source|trust this|Weights only load failed|Check the documentation", re.I)


def load_error_reason(exc: BaseException) -> str:
    """``exc``'s message without torch's advice on how to load the file unsafely; never empty."""
    text = str(exc)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1]
    parts = [p.strip() for p in re.split(r"(?<=[.!?])\s+|\n+", text) if p.strip()]
    text = " ".join(p for p in parts if not _UNSAFE_ADVICE.search(p))
    return text or type(exc).__name__
