"""Pictures of what a checkpoint believes (`lucidzero explain`, paper Figs. 1, 2, 3 and 5).

latent: real observations beside their VAE reconstructions.  imagine: the dynamics rolled from one
encoding under the actions taken, beside what happened.  tree: the search tree of one decision
with its best path.  curves: test reward during training.  report: one HTML page of them all.
`pictures.tensorboard_images` gives the learner the latent and imagined pictures as arrays.
"""
