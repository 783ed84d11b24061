FROM ghcr.io/fenics/dolfinx/dolfinx:v0.11.0

WORKDIR /src
COPY . /src
ENV DOLFINX_ST_SYSTEM_DOLFINX=1
ENV OMP_NUM_THREADS=1
RUN scripts/install.sh

CMD ["python3", "-m", "pytest", "-q", "-m", "not slow"]
