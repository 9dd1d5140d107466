# No callbacks (the trainer still checkpoints nothing; for quick experiments and tests).
{}
