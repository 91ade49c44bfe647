/* The one hand-written function of the kernel library (CMakeLists.txt): which of its instruction sets this CPU
   runs, read once by sosmc.sim.native.prebuilt. 2: AVX-512 (F, DQ, VL, BW), 1: AVX2 with FMA, 0: the baseline.
   GCC's and clang's __builtin_cpu_supports also check that the operating system saves the wider registers. */
int sosmc_cpu_level(void)
{
#if (defined(__x86_64__) || defined(__i386__)) && (defined(__GNUC__) || defined(__clang__))
    __builtin_cpu_init();
    if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512vl")
        && __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma"))
        return 2;
    if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma"))
        return 1;
#endif
    return 0;
}
