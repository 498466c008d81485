import { resolve } from 'node:path';
import { defineConfig } from 'vitest/config';

// Two pages: the mirror (index.html) and the classroom.  Relative base so the server can mount dist/ anywhere.
export default defineConfig({
  base: './',
  build: {
    outDir: 'dist',
    emptyOutDir: true,
    target: 'es2022',
    chunkSizeWarningLimit: 900, // three.js is most of it
    rollupOptions: {
      input: {
        index: resolve(import.meta.dirname, 'index.html'),
        classroom: resolve(import.meta.dirname, 'classroom.html'),
      },
    },
  },
  test: {
    include: ['test/**/*.test.ts'],
    environment: 'node',
  },
});
