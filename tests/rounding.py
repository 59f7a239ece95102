"""What two programs of the same update guarantee: its floats within rounding, after ONE update.

Another program (another vmapped learner count, a CQL block of another size, a shard_map'd
module) makes XLA's CPU code sum in another order, so floats round differently. After one update
they agree to about 1e-6 of a leaf's largest entry (tests/test_sharding.py, tests/test_pack.py,
tests/test_learner.py); every further update amplifies that, so a trained state is compared by
its draws and counters only, never by a tolerance on its floats.
"""
import numpy as np

ROUNDING = 1e-5  # of a leaf's largest entry, after one update (seen: up to 1e-6)


def assert_within_rounding(got, want, err_msg=""):
  """Floats of one update by two programs: |got - want| <= ROUNDING * max |want|. Scaled by the
  leaf, not per entry: an entry near 0 (a sum that cancels) has no relative precision."""
  got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
  assert got.shape == want.shape, err_msg
  np.testing.assert_allclose(got, want, rtol=0, atol=ROUNDING * np.abs(want).max(initial=1e-30),
                             err_msg=err_msg)
