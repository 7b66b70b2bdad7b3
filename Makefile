# Two entry points; each does whatever set-up is still missing.
VENV ?= .venv
STAMP := $(VENV)/.recon-installed

.PHONY: demo test setup clean

$(STAMP): pyproject.toml scripts/setup.sh
	bash scripts/setup.sh
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/recon run

test: $(STAMP)
	$(VENV)/bin/python -m pytest

clean:
	rm -rf $(VENV) outputs
