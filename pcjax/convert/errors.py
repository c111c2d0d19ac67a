"""Exceptions raised by the converter. Every message starts with the file it is about and fits on one line."""


class ConversionError(ValueError):
    """Base class: the file cannot be converted; the message says why."""


class NotACheckpointError(ConversionError):
    """The file is missing, empty, truncated, corrupted, or not a torch/safetensors file at all."""


class UnsafeCheckpointError(ConversionError):
    """The file needs arbitrary unpickling (it stores Python objects, not only tensors and containers)."""


class UnknownFormatError(ConversionError):
    """The file loads, but holds no ResNet weights in any layout the converter recognises."""


class ArchitectureError(ConversionError):
    """The architecture cannot be inferred, is not supported, or differs from the one requested."""


class BadValuesError(ConversionError):
    """The tensors fit the architecture but hold values the model cannot use (NaN or infinity)."""


class KeyMismatchError(ConversionError):
    """Tensors missing, unexpected or of the wrong shape. The lists hold every offending key, by name."""

    def __init__(self, path, missing=(), unexpected=(), mismatched=(), *, limit: int = 25):
        self.missing = list(missing)
        self.unexpected = list(unexpected)
        self.mismatched = list(mismatched)
        parts = []
        for label, names in (("missing", self.missing), ("unexpected", self.unexpected), ("wrong", self.mismatched)):
            if names:
                shown = ", ".join(names[:limit]) + (f", … (+{len(names) - limit} more)" if len(names) > limit else "")
                parts.append(f"{len(names)} {label}: {shown}")
        super().__init__(f"{path}: tensors do not match the architecture: " + "; ".join(parts))
