"""Files: volume readers, procedural scenes, TF files, PNG, atomic writes, checkpoints."""
