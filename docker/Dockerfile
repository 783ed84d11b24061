FROM ghcr.io/fenics/dolfinx/dolfinx:v0.11.0

# shared libraries the gmsh wheel needs (present on the development machines)
RUN apt-get update \
    && apt-get install -y --no-install-recommends libglu1-mesa libgl1 libxrender1 libxcursor1 \
       libxft2 libxinerama1 libfontconfig1 libx11-6 libgomp1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /src
COPY . /src
ENV DOLFINX_ST_SYSTEM_DOLFINX=1
ENV OMP_NUM_THREADS=1
RUN scripts/install.sh

CMD ["python3", "-m", "pytest", "-q", "-m", "not slow"]
