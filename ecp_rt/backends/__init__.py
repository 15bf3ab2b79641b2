"""Interface-board backends behind :class:`ecp_rt.hal.Board`, selected by name
(:data:`ecp_rt.hal.BACKENDS`).

Each backend module provides ``create_board(cfg: RigConfig, port: str | None, **options) -> Board``
(:func:`ecp_rt.hal.make_board` calls it):

- ``sim``: the simulated two-cart plant on a board-like sample clock (:mod:`ecp_rt.backends.sim`);
- ``serial``, ``can``: the interface board over a serial link or a CAN bus.
"""
