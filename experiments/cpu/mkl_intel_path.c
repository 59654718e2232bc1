/*
 * MKL's Intel code path on a non-Intel x86 CPU (README, "Speed": "MKL on AMD CPUs").
 *
 * The CPU build of torch links Intel's MKL into libtorch_cpu.so. Before MKL picks its kernels it
 * asks two functions of its own whether the processor is Intel's, and on any other vendor's it
 * takes generic ones, whatever instructions the CPU has. libtorch_cpu.so exports both and calls
 * them through the dynamic linker, so definitions loaded first (LD_PRELOAD) answer instead.
 * Both are needed: with the first alone MKL_VERBOSE=1 still names its generic kernels ("Intel(R)
 * Architecture processors"), with the second alone its SSE2 ones; with both, on the AMD EPYC of
 * README's figures, its AVX-512 ones. MKL still reads the instruction set from cpuid to choose
 * among its Intel kernels. On an Intel CPU it changes nothing.
 *
 * Build: make mkl-intel-path  (-> .venv/lib/libmkl_intel_path.so)
 * Use:   LD_PRELOAD=$PWD/.venv/lib/libmkl_intel_path.so make train
 */
int mkl_serv_intel_cpu_true(void) { return 1; }
int mkl_serv_intel_cpu(void) { return 1; }
