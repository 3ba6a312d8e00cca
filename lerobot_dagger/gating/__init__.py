"""Learned gates of the DAgger family: doubt estimators, gate networks, thresholds fit from data, saved bundles.

`doubt` (ensemble / MC-dropout variance of the first action), `networks` (the gate classifier and ThriftyDAgger's
twin Q), `thresholds` (quantile fits, the online refit, AUROC), `bundle` (what is saved next to a round's policy
checkpoint), `frames` (the aggregate's frames with the new policy's proposals, what gates are fit on).
"""
