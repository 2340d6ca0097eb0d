"""Robot adapters (franka: franky, kinova: Kortex API) and the ``Robot`` protocol they share.

The mock robot is in :mod:`oasis_client.sim`.
"""
