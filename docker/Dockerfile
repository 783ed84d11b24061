# The wheel route: a plain Debian (Python >= 3.12) base, the dolfinx-solver-real wheel stack,
# and the system packages it needs. Offline: pip installs only from docker/wheelhouse
# (made on the host by docker/wheelhouse.sh); apt needs the base's Debian mirror.
#
#   docker/local-base.sh                 # BASE made by debootstrap + docker import
#   docker/wheelhouse.sh                 # wheels for Python 3.13, manylinux x86_64
#   docker build --network host -f docker/Dockerfile -t dolfinx_st .
#
# BASE may be any Debian/Ubuntu image whose python3 is >= 3.12 and matches the wheelhouse's
# Python (DOLFINX_ST_PY of wheelhouse.sh), e.g. debian:trixie. The official-image route
# (system dolfinx) is docker/Dockerfile.official.
ARG BASE=dolfinx_st-base:trixie
FROM ${BASE} AS system
# python3-venv, python3-dev and gcc: the ffcx JIT compiles each form's C code through cffi,
# which needs a C compiler and Python.h/pyconfig.h; the rest: what the gmsh wheel loads
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
       python3 python3-venv python3-dev gcc libc6-dev \
       libglu1-mesa libgl1 libxrender1 libxcursor1 libxft2 libxinerama1 libfontconfig1 \
       libx11-6 libgomp1 \
    && rm -rf /var/lib/apt/lists/*

# the third-party wheels in a stage of their own: the wheelhouse stays out of the image
FROM system AS venv
COPY docker/wheelhouse /tmp/wheels
RUN python3 -m venv /opt/venv \
    && /opt/venv/bin/pip install -q --no-index --find-links /tmp/wheels \
       -r /tmp/wheels/requirements.txt

# the source tree without the wheelhouse
FROM system AS source
COPY . /src
RUN rm -rf /src/docker/wheelhouse

FROM system
COPY --from=venv /opt/venv /opt/venv
COPY --from=source /src /src
# MPIR_CVAR_CH4_CMA_ENABLE=0: MPICH (of the mpich wheel) sends large intra-node messages by
# cross-memory attach (process_vm_readv), which Docker's default seccomp profile allows only
# with CAP_SYS_PTRACE; without it the copy fails with EPERM and a 2-rank MUMPS solve spins
# forever. Disabled, MPICH copies through its shared-memory queues and needs no capability.
ENV PATH=/opt/venv/bin:$PATH \
    OMP_NUM_THREADS=1 \
    MPLBACKEND=Agg \
    MPIR_CVAR_CH4_CMA_ENABLE=0
WORKDIR /src
# the package itself, editable, with no index (its dependencies are all in /opt/venv)
RUN DOLFINX_ST_OFFLINE=1 scripts/install.sh /opt/venv

CMD ["python", "-m", "pytest", "-q", "-m", "not slow"]
