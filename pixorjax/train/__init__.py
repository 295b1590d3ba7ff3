"""Training: ray patterns and test cases (:mod:`.patterns`), PixOrNet+OpNet
(:mod:`.pixornet`), the metric embedding (:mod:`.metric`), super-resolution (:mod:`.sr`)."""
