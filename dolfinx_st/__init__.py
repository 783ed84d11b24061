"""dolfinx_st."""
