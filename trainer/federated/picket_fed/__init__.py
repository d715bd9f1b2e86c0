"""Picket's federated training on Flower: a thin ClientApp that hands each
round to the boat's Rust learner (`trainer edge`), and a ServerApp that
decodes the boats' compressed updates, averages them by example count,
evaluates and checkpoints every round, and pushes weights that pass into a
running picket-service."""
