# The argument conversions of the boundary, for the other compiled modules (features/_spacing.pyx).
from libc.stdint cimport int64_t

cdef object _array(object a, str name, tuple shape, Py_ssize_t min_rows=*)
cdef tuple _pair(object src, object dst, str a=*, str b=*, Py_ssize_t min_rows=*)
cdef double _number(object v, str name, double lo=*, double hi=*) except? -1.0
cdef int64_t _integer(object v, str name, int64_t lo, int64_t hi) except? -1
