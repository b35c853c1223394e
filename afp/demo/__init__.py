"""``afp demo``: the whole AFP loop on a simulated task, direct vs AFP, measured and reported."""
