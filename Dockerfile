# The ferl services (sim, capture, feature-learner, teacher) in one image; compose.yaml runs one
# container per service. CPU only: torch comes from PyTorch's CPU wheel index.
#   docker build -t ferl:0.1.0 .
#   docker run --rm ferl:0.1.0 serve sim --help
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    OMP_NUM_THREADS=1 \
    OPENBLAS_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

RUN useradd --create-home --uid 1000 ferl \
    && mkdir -p /recordings && chown ferl:ferl /recordings
WORKDIR /app

# Dependencies first (cached while only the code changes): the pinned list of pyproject.toml.
COPY pyproject.toml README.md ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml','rb'))['project']['dependencies']))" > /tmp/requirements.txt \
    && pip install --extra-index-url https://download.pytorch.org/whl/cpu -r /tmp/requirements.txt

# The code. Installed editable: the services read the message schemas from /app/schemas.
COPY ferl ./ferl
COPY services ./services
COPY schemas ./schemas
RUN pip install --no-deps -e . && python -c "import ferl, services.common.codec as c; c.schemas()"

USER ferl
VOLUME ["/recordings"]
ENTRYPOINT ["ferl"]
CMD ["--help"]
