"""Training the Depth-CNN from monocular video (Wang et al., CVPR 2018): networks, DDVO, losses, trainer.

Needs torch (``pip install .[train]``); the run-time package ``vo`` never imports this one.
"""
