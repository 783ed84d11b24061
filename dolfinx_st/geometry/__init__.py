r"""Geometry: from the level set :math:`\phi` to the space-time mapping :math:`\Theta_h`.

The modules follow the construction of the paper in order: time slab :math:`I_n`
(:mod:`.slab`), background space (:mod:`.space`), discrete level set :math:`\phi_h` and
:math:`\phi^{lin}` (:mod:`.levelset`), cut and active cells (:mod:`.reference_geometry`,
:mod:`.blending`), distances :math:`d_{h,i}` (:mod:`.distance`), Oswald average
:math:`P_h^\Gamma` (:mod:`.averaging`), extension into the neighbour layer
(:mod:`.extension`), the mapping :math:`\Theta_h` (:mod:`.mapping`) and its error
against the ideal mapping :math:`\Psi` (:mod:`.errors`).
"""
