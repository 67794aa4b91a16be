"""Small leaf pieces every part shares, so each is written once.

They live at the bottom of the layering (``teleop_rt -> policy, video, drivers, sim_backend -> kinematics``)
because the middle parts may not import each other or the runtime. Like the rest of ``kinematics`` they do no
I/O and start no threads: a clock read, sample statistics, argument types, a decision whether to log.
"""
