# Example GitHub Actions workflow: bake every asset under assets/ into LOD packs on each push, reuse
# the packs of unchanged assets (the content cache in out/packs/.instlod-cache), and fail the job if
# any asset fails to bake.  Copy to .github/workflows/bake-assets.yml.  See docs/pipeline.md.
name: bake-assets

on:
  push:
  pull_request:

jobs:
  bake:
    runs-on: ubuntu-latest
    timeout-minutes: 60
    steps:
      - uses: actions/checkout@v4

      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
          cache: pip

      - name: System libraries (software OpenGL for imposters, libGL for pymeshlab)
        run: sudo apt-get update -qq && sudo apt-get install -y -qq libosmesa6 libgl1 libopengl0

      - name: Install instlod with the bake extra
        run: python -m pip install -e ".[bake]"

      # Packs and their cache records from the last run on this branch (or main).  A restored folder
      # has new mtimes: the cache then compares the packs' SHA-256 and still hits.
      - name: Restore baked packs
        uses: actions/cache@v4
        with:
          path: out/packs
          key: packs-${{ runner.os }}-${{ hashFiles('pyproject.toml') }}-${{ github.sha }}
          restore-keys: |
            packs-${{ runner.os }}-${{ hashFiles('pyproject.toml') }}-

      # Exit code 6 if any asset failed; the step (and the job) then fails, after every other asset
      # has been baked and the report written.
      - name: Bake
        run: |
          status=0
          instlod bake assets/ -o out/packs/ -j "$(nproc)" --json > bake-report.json || status=$?
          python - <<'EOF'
          import json
          s = json.load(open("bake-report.json"))["summary"]
          print(f"{s['total']} assets: {s['ok']} baked, {s['cached']} cached, {s['failed']} failed "
                f"in {s['seconds']['total']:.1f} s")
          EOF
          exit "$status"

      - name: Failed assets
        if: failure()
        run: |
          python - <<'EOF'
          import json
          for a in json.load(open("bake-report.json"))["assets"]:
              if a["status"] == "failed":
                  print(f"::error file={a['source']}::{a['error']}")
              for w in a["warnings"]:
                  print(f"::warning file={a['source']}::{w}")
          EOF

      - name: Upload the report and the packs
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: lod-packs
          path: |
            bake-report.json
            out/packs/**/*.lodpack
          if-no-files-found: warn
