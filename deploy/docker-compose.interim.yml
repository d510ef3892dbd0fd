# Interim override, used by deploy/test-compose.sh while `policystop benchmark` does not exist yet
# (it switches to the real commands of docker-compose.yml by itself once the client image has them):
#   prepare   collects 10 feeding demonstrations (pybullet in the container) and writes the fixture
#             bundles of tests/fixtures/make_bundles.py to /work/runs/models
#   client    deploy/interim/fixture_evaluate.py: ScoreEpisodes + guarded StopCheck episodes
#             against server:50051, summary.{json,md} in the report folder
services:
  prepare:
    command: ["bash", "-c", "policystop collect --task feeding --episodes ${POLICYSTOP_INTERIM_EPISODES:-10} --out /work/runs/demo.zarr && python /fixtures/make_bundles.py /work/runs/models"]
    volumes:
      - ../tests/fixtures:/fixtures:ro
  client:
    command: ["python", "/interim/fixture_evaluate.py", "--server", "server:50051", "--report", "/report"]
    environment:
      PYTHONPATH: /fixtures
    volumes:
      - ../tests/fixtures:/fixtures:ro
      - ./interim:/interim:ro
  client-2:
    command: ["python", "/interim/fixture_evaluate.py", "--server", "server:50051", "--report", "/report/client-2", "--seed", "1"]
    environment:
      PYTHONPATH: /fixtures
    volumes:
      - ../tests/fixtures:/fixtures:ro
      - ./interim:/interim:ro
