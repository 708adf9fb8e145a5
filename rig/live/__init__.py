"""live: beside a run, the model twin, the residual bands and the rerun stream.
May import rig.run, rig.session and model; the runner sees it only as a listener.
"""
