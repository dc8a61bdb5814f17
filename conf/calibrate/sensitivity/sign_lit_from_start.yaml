# @package _global_
# The light sign on during the stand-still too (issue 8's stand-still world).
env:
  sign_lit_from: start
