"""Per-episode records, the statistics over them (aggregate) and their markdown tables."""
