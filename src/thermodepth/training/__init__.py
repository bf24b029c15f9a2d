"""Training stage library: samples and augmentation (``dataset``), the loop (``loop``),
per-epoch validation (``validation``), resuming (``resume``) and figures (``figures``)."""
