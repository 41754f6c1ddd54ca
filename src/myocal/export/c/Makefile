# Build the generated myocal model: a shared library and the example program.
CC ?= cc
CFLAGS ?= -O2 -Wall -Wextra
all: libmyocal_model.so example
libmyocal_model.so: myocal_model.c myocal_equilibrium.c myocal_model.h myocal.h
	$(CC) $(CFLAGS) -fPIC -shared -o $@ myocal_model.c myocal_equilibrium.c -lm
example: example.c libmyocal_model.so
	$(CC) $(CFLAGS) -o $@ example.c -L. -lmyocal_model -lm -Wl,-rpath,'$$ORIGIN'
clean:
	rm -f libmyocal_model.so example
.PHONY: all clean
