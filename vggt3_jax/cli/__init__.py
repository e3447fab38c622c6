"""The command lines (infer.py, eval.py, train.py and the console scripts); `entry` imports nothing heavy."""
