"""Training: one loop for the three networks (:mod:`.loop`, per-network learning rates in
:mod:`.optim`); ray patterns and test cases (:mod:`.patterns`); PixOrNet+OpNet
(:mod:`.pixornet`), its checkpoints (:mod:`.checkpoints`) and whole runs into a folder
(:mod:`.runs`); the metric embedding (:mod:`.metric`, :mod:`.objectives`);
super-resolution (:mod:`.sr`, :mod:`.sr_pairs`)."""
