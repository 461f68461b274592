// A bounded window of samples, one Float64Array per column.
//
// Each value is written twice, at i and i + capacity, so the newest `length` samples are
// always one contiguous subarray: the charts get zero-copy views and memory never grows.

export class ColumnRing {
  /**
   * @param {string[]} columns column names
   * @param {number} capacity samples kept (the oldest are overwritten)
   */
  constructor(columns, capacity) {
    this.columns = columns;
    this.capacity = capacity;
    this.buffers = Object.fromEntries(columns.map((c) => [c, new Float64Array(2 * capacity)]));
    this.head = 0; // next write index in [0, capacity)
    this.length = 0;
  }

  clear() {
    this.head = 0;
    this.length = 0;
  }

  /** Append one sample; `row(name)` gives the value of each column (NaN for a missing one). */
  push(row) {
    const h = this.head;
    for (const c of this.columns) {
      const v = row(c);
      const buf = this.buffers[c];
      buf[h] = v;
      buf[h + this.capacity] = v;
    }
    this.head = (h + 1) % this.capacity;
    if (this.length < this.capacity) this.length += 1;
  }

  /** The newest samples of a column, oldest first (a view, valid until the next push). */
  view(column) {
    const begin = (this.head - this.length + this.capacity) % this.capacity;
    return this.buffers[column].subarray(begin, begin + this.length);
  }

  /** The newest value of a column, or NaN when empty. */
  last(column) {
    if (this.length === 0) return NaN;
    const i = (this.head - 1 + this.capacity) % this.capacity;
    return this.buffers[column][i];
  }
}
