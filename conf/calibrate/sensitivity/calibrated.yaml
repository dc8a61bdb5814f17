# @package _global_
# The calibrated world itself (conf/ defaults): the row the others are read against.
