"""Pictures of the pipeline's answers (:mod:`slprnet.visualize.overlay`), torch-free and matplotlib-free."""
