"""Dataset layouts, readers, validation and extraction (raw ViViD → processed)."""
