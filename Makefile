# The two set-up commands of the README: `make shards` and `make test`.
CARGO ?= cargo
BIN := target/release/unitedvln

.PHONY: shards test bench clean build

build:
	$(CARGO) build --release --locked

# Runs the default pipeline on the embedded simulator into out/default.
shards: build
	$(BIN) run pipelines/default.toml

# Tests run in release: the ray caster and projection are exercised over whole images.
test:
	$(CARGO) test --release --locked
	tools/python_tests.sh

bench:
	$(CARGO) bench --locked --bench simulator
	$(CARGO) bench --locked --bench splat
	$(CARGO) bench --locked --bench clip
	$(CARGO) bench --locked --bench stq
	$(CARGO) bench --locked --bench storage
	$(CARGO) bench --locked --bench splat_backward
	$(CARGO) bench --locked --bench volume

clean:
	rm -rf out
