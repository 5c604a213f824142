"""Registration stages: the training-free matcher, robust estimators, Gaussian superpoint registration."""
