# The pipeline as make rules, one per stage file: a second `make` does nothing, and touching
# a stage's output re-runs only the stages after it.
#
#   make -f scripts/pipeline.mk IMAGES=sample_data/images WS=work/mk \
#        CAMERA="--intrinsics sample_data/K.txt"
#
# SFM is the command (default `sfm`); FLAGS are passed to every stage (e.g. --config FILE).
SFM ?= sfm
IMAGES ?= sample_data/images
WS ?= work/pipeline
CAMERA ?=
FLAGS ?= -q

IMAGE_FILES := $(shell find $(IMAGES) -type f 2>/dev/null)

all: $(WS)/sparse/0/images.bin

$(WS)/features.h5: $(IMAGE_FILES)
	$(SFM) detect $(IMAGES) -w $(WS) $(CAMERA) $(FLAGS)

$(WS)/matches.h5: $(WS)/features.h5
	$(SFM) match -w $(WS) $(FLAGS)

$(WS)/stages/bootstrap/images.bin: $(WS)/matches.h5
	$(SFM) bootstrap -w $(WS) $(FLAGS)

$(WS)/stages/triangulated/images.bin: $(WS)/stages/bootstrap/images.bin
	$(SFM) triangulate -w $(WS) $(FLAGS)

$(WS)/stages/registered/0/images.bin: $(WS)/stages/triangulated/images.bin
	$(SFM) register -w $(WS) $(FLAGS)

$(WS)/sparse/0/images.bin: $(WS)/stages/registered/0/images.bin
	$(SFM) bundle-adjust -w $(WS) $(FLAGS)

.PHONY: all
