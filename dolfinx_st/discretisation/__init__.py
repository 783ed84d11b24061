r"""Discretisations on :math:`Q_h`: the ghost penalty and the stabilised L² projection."""
