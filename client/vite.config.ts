import { resolve } from 'node:path';
import { defineConfig } from 'vitest/config';

// Two pages: the mirror (index.html, served at /) and the classroom (classroom.html, served at /classroom/{room}).
// Absolute base: /classroom/{room} is one level down, so relative asset URLs would miss; MOUTHPIECE_CLIENT_BASE
// builds for a server that mounts the client under another prefix.
export default defineConfig({
  base: process.env.MOUTHPIECE_CLIENT_BASE ?? '/',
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
    include: ['test/**/*.test.ts', 'test/**/*.test.mjs'],
    environment: 'node',
  },
});
