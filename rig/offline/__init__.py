"""offline: after a run, on recorded sessions: the model executor, reports, fits, trends, export.
May import rig.live, rig.run, rig.session and model; never drivers' instruments.
"""
