"""ALOHA bimanual MuJoCo scenes (transfer cube, insertion) on gym-aloha's MJCF, and their scripted experts."""
