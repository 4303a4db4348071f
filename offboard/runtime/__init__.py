"""The process around a command: how an entry point (``offboard``, ``python -m mock_fcu``) ends
(:func:`offboard.runtime.process_exit.leave`). Standard library only: the bottom layer.
"""
